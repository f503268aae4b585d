"""aracmm: a 6-DoF stepper arm with a touch probe as a coordinate measuring machine."""

from aracmm.errors import AracmmError

__version__ = "0.1.0"
__all__ = ["AracmmError", "__version__"]
