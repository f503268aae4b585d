"""The symmetric trapezoidal time law of the path parameter, and its fit to the joint limits.

One law for a whole move: :func:`fit_law` finds the fastest trapezoid in ``u`` under which every
joint stays within its speed and acceleration limits at every sample (including the
``q''(u) u'^2`` term of a curved joint path) and the tool within its caps. Times in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

#: Candidate cruise rates tried by the time law (the best total duration is kept).
_LAW_CANDIDATES = 48


@dataclass(frozen=True)
class TimeLaw:
    """Symmetric trapezoidal law of the path parameter: ``u(0) = 0``, ``u(T) = 1``, at rest at
    both ends, constant acceleration ``a`` (1/s^2) up to the rate ``v`` (1/s), then cruise.

    Use :meth:`make`, which lowers ``v`` to the triangle's peak when the move is too short to
    reach it.
    """

    v: float
    a: float

    @classmethod
    def make(cls, v: float, a: float) -> TimeLaw:
        if not (v > 0 and a > 0 and math.isfinite(v) and math.isfinite(a)):
            raise ValueError(f"time law needs positive finite rate and acceleration, got {v}, {a}")
        return cls(min(v, math.sqrt(a)), a)

    @property
    def t_acc(self) -> float:
        return self.v / self.a

    @property
    def u_acc(self) -> float:
        return 0.5 * self.v * self.t_acc

    @property
    def duration_s(self) -> float:
        return 2.0 * self.t_acc + (1.0 - 2.0 * self.u_acc) / self.v

    def scaled(self, k: float) -> TimeLaw:
        """The same motion ``k`` times slower (rates / k, accelerations / k^2)."""
        return TimeLaw.make(self.v / k, self.a / (k * k))

    def time_at(self, u: ArrayLike) -> F64:
        ua = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        ta, ua_, tt = self.t_acc, self.u_acc, self.duration_s
        return np.where(
            ua < ua_,
            np.sqrt(2.0 * ua / self.a),
            np.where(
                ua <= 1.0 - ua_,
                ta + (ua - ua_) / self.v,
                tt - np.sqrt(np.maximum(2.0 * (1.0 - ua) / self.a, 0.0)),
            ),
        )

    def position_at(self, t: ArrayLike) -> F64:
        tt = self.duration_s
        ta = np.clip(np.asarray(t, dtype=float), 0.0, tt)
        r = tt - ta
        return np.where(
            ta < self.t_acc,
            0.5 * self.a * ta * ta,
            np.where(
                r > self.t_acc,
                self.u_acc + (ta - self.t_acc) * self.v,
                1.0 - 0.5 * self.a * r * r,
            ),
        )


def _trapezoid_duration(v: F64, a: F64) -> F64:
    """Vectorised :attr:`TimeLaw.duration_s` for candidate (v, a) pairs (inf where a <= 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        vp = np.minimum(v, np.sqrt(np.maximum(a, 0.0)))
        t = vp / a + 1.0 / vp
    return np.where(a > 0, t, np.inf)


def fit_law(dq: F64, ddq: F64, vj: F64, aj: F64, v_cap: float, a_cap: float) -> TimeLaw:
    """The fastest symmetric trapezoid in u with ``|q'| u' <= vj`` and
    ``|q''| u'^2 + |q'| |u''| <= aj`` at every sample (plus ``u' <= v_cap``, ``|u''| <= a_cap``).

    ``dq``, ``ddq`` ``(K, 6)`` are dq/du and d2q/du2 at the samples; ``vj``, ``aj`` ``(6,)``.
    The acceleration term bounds ``q'' u'^2 + q' u''`` for every rate up to the cruise rate, so
    it holds on the ramps as well as on the cruise.
    """
    absd = np.abs(dq)
    absdd = np.abs(ddq)
    with np.errstate(divide="ignore"):
        v_joint = float(np.min(np.where(absd > 0, vj / np.where(absd > 0, absd, 1.0), np.inf)))
        v_curve = float(
            np.min(np.where(absdd > 0, np.sqrt(aj / np.where(absdd > 0, absdd, 1.0)), np.inf))
        )
    v_hi = min(v_cap, v_joint, v_curve)
    if not math.isfinite(v_hi):
        raise ValueError("a move that moves nothing has no time law")
    v = v_hi * np.linspace(1.0 / _LAW_CANDIDATES, 1.0, _LAW_CANDIDATES)
    # the binding samples: only those with the largest |q'| or |q''| per joint can bind
    num = aj[None, None, :] - absdd[None] * (v * v)[:, None, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(absd[None] > 0, num / absd[None], np.where(num >= 0, np.inf, -np.inf))
    a = np.minimum(a_cap, ratio.reshape(v.shape[0], -1).min(axis=1))
    dur = _trapezoid_duration(v, a)
    best = int(np.argmin(dur))
    return TimeLaw.make(float(v[best]), float(a[best]))
