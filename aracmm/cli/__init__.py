"""The ``aracmm`` command line: a thin click layer over the library.

Each command parses its arguments, calls one library function (for what the arm does: one
procedure of :mod:`aracmm.procedures`) and prints the result (``--json`` for machines). Errors
a user can cause are :class:`~aracmm.errors.AracmmError`; they are turned into one line on
stderr and exit code 2 in one place (:class:`AracmmGroup`, in :mod:`aracmm.cli._common`).
"""

from __future__ import annotations

from aracmm.cli import align as _align  # noqa: F401  (registers its commands)
from aracmm.cli import calibrate as _calibrate  # noqa: F401  (registers its commands)
from aracmm.cli import compare as _compare  # noqa: F401  (registers its commands)
from aracmm.cli import doctor as _doctor  # noqa: F401  (registers its commands)
from aracmm.cli import firmware as _firmware  # noqa: F401  (registers its commands)
from aracmm.cli import fit as _fit  # noqa: F401  (registers its commands)
from aracmm.cli import jog as _jog  # noqa: F401  (registers its commands)
from aracmm.cli import kin as _kin  # noqa: F401  (registers its commands)
from aracmm.cli import link as _link  # noqa: F401  (registers its commands)
from aracmm.cli import metrology as _metrology  # noqa: F401  (registers its commands)
from aracmm.cli import motion as _motion  # noqa: F401  (registers its commands)
from aracmm.cli import probe_point as _probe_point  # noqa: F401  (registers its commands)
from aracmm.cli import scan as _scan  # noqa: F401  (registers its commands)
from aracmm.cli import teach as _teach  # noqa: F401  (registers its commands)
from aracmm.cli._common import AracmmGroup, main_group

__all__ = ["AracmmGroup", "main", "main_group"]


def main() -> None:
    main_group(prog_name="aracmm")
