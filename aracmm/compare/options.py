"""What a comparison is asked to do: :class:`CompareOptions`, the defaults, and the errors it
raises on unusable input."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.errors import AracmmError

F64 = NDArray[np.float64]

#: Default reference sampling density, points per mm² (a sample every 0.5 mm on average).
DEFAULT_DENSITY = 4.0
#: Default approach direction of the probe: straight down.
DEFAULT_APPROACH = (0.0, 0.0, -1.0)
#: Percentiles (in percent) reported for each side's distances.
PERCENTILES = (50.0, 90.0, 95.0, 99.0)

Backend = Literal["auto", "igl", "numpy"]
Mode = Literal["exact", "points"]
Crop = Literal["auto", "none"]
Align = Literal["none", "icp"]


class NoOverlapError(AracmmError):
    """The scan and the reference do not overlap (wrong frame, wrong file, wrong approach)."""


class CompareInputError(AracmmError):
    """Arrays handed to the comparison are unusable (empty, non-finite, degenerate)."""


@dataclass(frozen=True, eq=False)
class CompareOptions:
    """How :func:`aracmm.compare.compare_scan` compares a scan with its reference.

    The fields are checked when the comparison runs (:meth:`check`), in the order the scan's
    arrays are checked first. Options compare by identity (``init_transform`` is an array); use
    :func:`dataclasses.replace` to derive variants."""

    #: ``"exact"``: point-to-surface distances both ways; ``"points"``: the plain point-set
    #: Chamfer distance between the scan's points and the reference samples (KD-trees).
    mode: Mode = "exact"
    #: ``"auto"``: only the reference surface the scan could see (facing the probe, inside the
    #: scan's footprint, not occluded); ``"none"``: the whole reference.
    crop: Crop = "auto"
    #: The probe's direction of travel in the scan's frame (any length; normalised).
    approach: ArrayLike = DEFAULT_APPROACH
    #: Reference sampling density, points per mm² (uniform by area).
    density: float = DEFAULT_DENSITY
    #: Seed of the reference sampling (``numpy.random.default_rng``; also ICP's guesses).
    seed: int = 0
    #: ``"icp"``: rigid ICP of the scan onto the reference first (no scale, no reflection).
    align: Align = "none"
    #: ``ref_T_scan`` ``(4, 4)`` (mm): applied as is with ``align="none"``, ICP's start with
    #: ``align="icp"`` (default: the best principal-axes guess).
    init_transform: ArrayLike | None = None
    #: Also compute signed deviations per scan point (positive outside the material).
    signed: bool = False
    #: A reference triangle faces the probe when ``n . (-approach) > facing_min_cos``
    #: (dimensionless cosine; 0: any front-facing triangle).
    facing_min_cos: float = 0.0
    #: Percentiles (in percent) of each side's distances in the report.
    percentiles: Sequence[float] = PERCENTILES
    #: Closest-point backend: ``"igl"`` (libigl's AABB tree), ``"numpy"`` or ``"auto"``.
    backend: Backend = "auto"

    def check(self) -> None:
        """Raise :class:`CompareInputError` for an unknown mode or crop, or a density that is
        not a positive number."""
        if self.mode not in ("exact", "points"):
            raise CompareInputError(f"mode must be 'exact' or 'points', got {self.mode!r}")
        if self.crop not in ("auto", "none"):
            raise CompareInputError(f"crop must be 'auto' or 'none', got {self.crop!r}")
        if not self.density > 0 or not math.isfinite(self.density):
            raise CompareInputError(f"sampling density must be positive, got {self.density}")


def unit_direction(v: ArrayLike) -> F64:
    """``v`` ``(3,)`` scaled to unit length; :class:`CompareInputError` for a zero or
    non-finite vector."""
    a = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(a))
    if not n > 0 or not math.isfinite(n):
        raise CompareInputError(f"the approach direction must be a non-zero vector, got {a}")
    return a / n
