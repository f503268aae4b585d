"""Each touch's own uncertainty along the normal, for weighting it in the identification
(:mod:`aracmm.calibration.identify`): a contact lies anywhere between the two step states that
bracket it (``b`` apart along the approach, mm), plus what the touch scatters beyond that (the
floor: the probe's repeatability and what the model does not describe). Pure math; mm."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]


def fit_floor_mm(
    residuals_mm: ArrayLike, bracket_mm: ArrayLike, lo_mm: float, hi_mm: float
) -> float:
    """The scatter ``s`` (mm, within ``[lo_mm, hi_mm]``) that touches keep beyond their
    brackets: the ``s`` at which the residuals normalised by :func:`touch_sigma_mm`,
    ``z = r / sqrt(b^2 / 12 + s^2)``, have a mean square of one (each ``z^2`` capped at 25, so
    that a few wild touches do not set it; a variance, not a median: the contact's uniform
    part is not normal). It is the probe's repeatability where the model describes the arm,
    more where it does not (an arm that yields under the trigger force, a probe with lobing):
    the weights of the narrow brackets follow what is really left of them. The residuals of a
    fit are a little smaller than the touches' errors (by its degrees of freedom): ``s`` is
    then a little low. Brackets not known (NaN) are left out; none known: ``hi_mm``."""
    r = np.asarray(residuals_mm, dtype=float).reshape(-1)
    b = np.asarray(bracket_mm, dtype=float).reshape(-1)
    if r.shape != b.shape or not 0 < lo_mm <= hi_mm:
        raise ValueError("one bracket per residual, and 0 < lo_mm <= hi_mm")
    known = np.isfinite(b)
    if not known.any():
        return float(hi_mm)
    r2, v = r[known] ** 2, b[known] ** 2 / 12.0

    def mean_square(s: float) -> float:  # decreasing in s
        return float(np.mean(np.minimum(r2 / (v + s * s), 25.0)))

    if mean_square(lo_mm) <= 1.0:
        return float(lo_mm)
    if mean_square(hi_mm) >= 1.0:
        return float(hi_mm)
    a, c = math.log(lo_mm), math.log(hi_mm)
    for _ in range(50):  # bisection in log s: 1e-13 relative
        m = 0.5 * (a + c)
        a, c = (m, c) if mean_square(math.exp(m)) > 1.0 else (a, m)
    return float(math.exp(0.5 * (a + c)))


def touch_sigma_mm(bracket_mm: ArrayLike, probe_noise_mm: float, unknown_mm: float) -> F64:
    """Each touch's standard deviation along the normal (mm): the contact lies anywhere
    between the two step states that bracket it, ``bracket_mm`` apart along the approach (a
    uniform distribution: ``b / sqrt(12)``), plus the probe's own noise ``probe_noise_mm``
    (independent: added in quadrature). A touch whose bracket is not known (NaN) gets
    ``unknown_mm``."""
    b = np.asarray(bracket_mm, dtype=float).reshape(-1)
    known = np.isfinite(b)
    if probe_noise_mm <= 0 or unknown_mm <= 0 or np.any(b[known] < 0):
        raise ValueError("brackets must be >= 0, the probe noise and unknown_mm > 0 (mm)")
    sg = np.sqrt(np.where(known, b, 0.0) ** 2 / 12.0 + probe_noise_mm**2)
    return np.asarray(np.where(known, sg, unknown_mm), dtype=float)
