"""The probe's trigger lag: how far past the contact a touch at speed ``v`` triggers, and how
to measure it through the arm's step quantization.

A touch-trigger probe reports the contact a little late: its switch and the board's input
filter take a time ``tau`` (the trigger delay), during which the ball moves on by ``v * tau``
along the approach. Pre-travel and the arm's yield under the trigger force add an offset that
does not depend on the speed; qualification at one speed absorbs both into the effective tip
diameter, which is then right at that speed only. With the lag known, a touch at speed ``v``
is moved back along its approach by ``tau * (v - v_ref)`` (:func:`lag_correction_mm`,
``v_ref`` the speed the diameter was qualified at), so a fast single touch measures what the
slow touch of the qualification would have.

Measuring ``tau`` is harder than it looks: on this arm a touch latches at a whole step state,
so each touch is known only to a bracket of 0.04-0.2 mm along the approach, while ``v * tau``
is about 0.015 mm at 30 mm/s. Averaging touches would need hundreds of them. Instead every
fast touch is followed by a vernier touch (:meth:`aracmm.machine.ArmMachine.refine_contact`)
that locates the same contact to about 0.01 mm at a slow pace: the trigger of the fast touch
then lies in a known interval relative to the vernier contact, ``[a_i, b_i]`` (the states
before and at the latch, minus the vernier contact, along the approach). The trigger offset
``c + tau * v_i`` lies inside every interval; the intervals' positions against the step grid
differ from touch to touch, so their intersection narrows like ``b / n`` rather than the
``b / sqrt(n)`` of an average. :func:`fit_lag` takes the mean of the intervals' likelihood over
``c`` and ``tau``, with a Gaussian noise (the probe's repeatability and the vernier's residual
bracket).

Pure math: lengths in mm, speeds in mm/s, times in s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import log_ndtr

from aracmm.errors import AracmmError

F64 = NDArray[np.float64]

#: The noise scale of an offset (mm): the probe's repeatability (a few micrometres) and the
#: vernier contact's residual bracket (half of about 0.01 mm), together.
DEFAULT_SIGMA_MM = 0.004


class TriggerLagError(AracmmError):
    """The touches cannot give a trigger lag (too few, one speed only, intervals that say
    the surface moved)."""


def lag_correction_mm(lag_s: float, speed_mm_s: float, reference_speed_mm_s: float) -> float:
    """How far (mm) a touch at ``speed_mm_s`` triggered beyond one at the reference speed:
    ``lag_s * (speed - reference)``; move the ball centre back along the approach by this."""
    return float(lag_s) * (max(float(speed_mm_s), 0.0) - float(reference_speed_mm_s))


@dataclass(frozen=True)
class LagFit:
    """The trigger lag fitted from interval-censored offsets (:func:`fit_lag`).

    ``lag_s``: tau (s); ``offset_mm``: the places' offsets at speed 0 (relative to their
    reference points), averaged; ``sigma_mm``: the noise scale assumed; ``lag_sd_s``: the
    standard deviation of tau's posterior; ``n``: touches used;
    ``inconsistent``: touches whose interval misses the fitted offset by more than 4 sigma."""

    lag_s: float
    offset_mm: float
    sigma_mm: float
    lag_sd_s: float
    n: int
    inconsistent: int


def _log_interval_prob(lo: F64, hi: F64, mu: F64, sigma: float) -> F64:
    """log P(lo < mu + sigma * Z < hi), Z standard normal, stable in both tails."""
    u = (hi - mu) / sigma
    v = (lo - mu) / sigma
    # P = Phi(u) - Phi(v); where both are far in the upper tail use the symmetric form
    flip = v > 0.0
    a = np.where(flip, -v, u)
    b = np.where(flip, -u, v)
    la, lb = log_ndtr(a), log_ndtr(b)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = la + np.log1p(-np.exp(np.minimum(lb - la, 0.0)))
    return np.where(np.isfinite(out), out, -1e6)


def fit_lag(
    lo: ArrayLike,
    hi: ArrayLike,
    speed: ArrayLike,
    group: ArrayLike | None = None,
    sigma_mm: float = DEFAULT_SIGMA_MM,
) -> LagFit:
    """Fit ``offset_i = c_g + tau * speed_i + noise`` to offsets known only to lie in
    ``[lo_i, hi_i]`` (mm; ``speed`` mm/s; ``group`` the touch's place ``g``, each with an
    offset ``c_g`` of its own, since only the growth with speed at one place is wanted: None,
    one place). ``tau`` is the mean of its likelihood (a flat prior's posterior), every
    ``c_g`` integrated out, the noise Gaussian with ``sigma_mm``. Not the maximum: where the
    intervals overlap, the likelihood is a plateau with its mode anywhere on it; nor is the
    noise scale fitted, as the likelihood grows without bound as it shrinks wherever the
    intervals have a common point (it is a property of the probe, given). Needs three touches
    or more at each end of the span of speeds. ``offset_mm`` of the result: the mean of the
    ``c_g`` at their posterior means given ``tau``."""
    lo_a = np.asarray(lo, dtype=float).ravel()
    hi_a = np.asarray(hi, dtype=float).ravel()
    v = np.asarray(speed, dtype=float).ravel()
    g = np.zeros(len(v), dtype=np.int64) if group is None else np.asarray(group).ravel()
    if not (lo_a.shape == hi_a.shape == v.shape == g.shape):
        raise TriggerLagError("the intervals, speeds and groups must have the same length")
    if not (math.isfinite(sigma_mm) and sigma_mm > 0):
        raise TriggerLagError(f"the noise scale must be positive, got {sigma_mm:g} mm")
    ok = np.isfinite(lo_a) & np.isfinite(hi_a) & np.isfinite(v)
    lo_a, hi_a = np.minimum(lo_a[ok], hi_a[ok]), np.maximum(lo_a[ok], hi_a[ok])
    v, g = v[ok], g[ok]
    speeds = np.unique(np.round(v))
    split = 0.5 * (float(v.min()) + float(v.max())) if len(v) else 0.0
    if min(int(np.sum(v < split)), int(np.sum(v >= split))) < 3 or float(np.ptp(v)) < 1.0:
        raise TriggerLagError(
            "the trigger lag needs three touches or more at each end of a span of speeds of"
            f" 1 mm/s or more; got {len(v)} touches at"
            f" {', '.join(f'{s:g}' for s in speeds) or 'none'} mm/s"
        )
    vs = float(np.ptp(v))
    width = max(float(np.median(hi_a - lo_a)), sigma_mm)
    places = [np.flatnonzero(g == k) for k in np.unique(g)]
    # tau's posterior on a grid, zoomed in twice; each place's offset integrated on a grid
    t_cen, t_half = 0.0, 4.0 * width / vs
    for _ in range(3):
        taus = t_cen + np.linspace(-t_half, t_half, TAU_GRID)
        ll = sum(_place_loglik(lo_a[i], hi_a[i], v[i], taus, sigma_mm, width) for i in places)
        w = np.exp(ll - np.max(ll))
        w /= w.sum()
        t_cen = float((w * taus).sum())
        sd = math.sqrt(max(float((w * (taus - t_cen) ** 2).sum()), 0.0))
        t_half = max(6.0 * sd, 2.0 * t_half / TAU_GRID)
    tau = t_cen
    offsets = [_place_offset(lo_a[i], hi_a[i], v[i], tau, sigma_mm, width) for i in places]
    mu = np.empty(len(v))
    for i, c_g in zip(places, offsets, strict=True):
        mu[i] = c_g + tau * v[i]
    miss = np.maximum(lo_a - mu, mu - hi_a)
    return LagFit(
        float(tau), float(np.mean(offsets)), float(sigma_mm), sd, len(v),
        int(np.sum(miss > 4 * sigma_mm)),
    )  # fmt: skip


#: Grid sizes of :func:`fit_lag`: tau, and each place's offset.
TAU_GRID = 61
OFFSET_GRID = 81


def _offset_grid(lo: F64, hi: F64, v: F64, taus: F64, width: float) -> F64:
    """``(OFFSET_GRID,)`` offsets of one place covering every tau in ``taus`` (mm)."""
    a = float(np.min(lo[:, None] - taus[None, :] * v[:, None])) - width
    b = float(np.max(hi[:, None] - taus[None, :] * v[:, None])) + width
    return np.linspace(a, b, OFFSET_GRID)


def _place_loglik(lo: F64, hi: F64, v: F64, taus: F64, sigma: float, width: float) -> F64:
    """``(len(taus),)`` log of one place's likelihood at each tau, its offset integrated out
    (a flat prior over a range wider than every interval)."""
    cs = _offset_grid(lo, hi, v, taus, width)
    mu = cs[None, None, :] + taus[None, :, None] * v[:, None, None]  # (touch, tau, offset)
    ll = _log_interval_prob(lo[:, None, None], hi[:, None, None], mu, sigma).sum(axis=0)
    top = ll.max(axis=1, keepdims=True)
    return top[:, 0] + np.log(np.exp(ll - top).sum(axis=1))


def _place_offset(lo: F64, hi: F64, v: F64, tau: float, sigma: float, width: float) -> float:
    """One place's offset: its posterior mean given ``tau`` (mm)."""
    cs = _offset_grid(lo, hi, v, np.array([tau]), width)
    mu = cs[None, :] + tau * v[:, None]
    ll = _log_interval_prob(lo[:, None], hi[:, None], mu, sigma).sum(axis=0)
    w = np.exp(ll - np.max(ll))
    return float((w * cs).sum() / w.sum())


def contact_speed_mm_s(kin: Any, plan: Any, steps: ArrayLike) -> float:
    """The tip's speed (mm/s) in the segment of ``plan`` where the state ``steps`` was
    latched: the chord of that segment over its duration (a touch during the acceleration
    comes slower than the search's speed); nan when the state is not on the plan."""
    from aracmm import kinematics as K
    from aracmm.motion.states import locate

    at = locate(plan, steps)
    if at is None:
        return math.nan
    k = at[0]
    if plan.ends_q is not None:  # the planned joints, before rounding to steps
        q = np.asarray(plan.ends_q, dtype=float)[k : k + 2]
    else:
        deltas = np.asarray(plan.steps, dtype=np.int64)
        a = np.asarray(plan.start_steps, dtype=np.int64).reshape(6) + deltas[:k].sum(axis=0)
        q = K.steps_to_angles(kin, np.stack([a, a + deltas[k]]))
    ends = K.fk(kin, q)[:, :3, 3]
    return float(np.linalg.norm(ends[1] - ends[0])) / (float(plan.duration_us[k]) * 1e-6)
