"""Identification of the kinematic error model from probe touches on reference spheres.

Pure math, no I/O. A touch is the joint angles (rad, from the latched step counts) at a probe
trigger on artefact k, a sphere of known radius ``R_k`` with an unknown centre ``c_k``; the ball
centre is then at ``R_k + r`` from it (``r`` the probe ball's effective radius, mm). Ball bars
(two spheres at a calibrated centre distance) fix the scale. :func:`identify` estimates the
identifiable subset of :data:`aracmm.calibration.model.PARAM_NAMES` and every centre by robust
least squares; :func:`rezero` re-identifies only the joint zeros against known centres (after
homing); :func:`heldout_errors` compares two models on other configurations.

Gauge: a rigid motion of the whole arm and of every centre together changes no residual, so
the base correction is not observable from touches; it is kept at the start value while
solving (with J1's zero and d1, which act like a base rotation about and shift along the J1
axis), and set afterwards, as a datum, from a rigid fit of the identified centres to the
artefacts' nominal positions (at least 3 not on a line). See docs/calibration.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from aracmm import kinematics as K
from aracmm.calibration import model as M
from aracmm.calibration.weights import fit_floor_mm as fit_floor_mm
from aracmm.calibration.weights import touch_sigma_mm as touch_sigma_mm
from aracmm.errors import AracmmError
from aracmm.fitting import FitError, fit_sphere

F64 = NDArray[np.float64]

#: Parameters considered by default: every joint term and the tool (the base is the gauge).
DEFAULT_CANDIDATES: tuple[str, ...] = tuple(n for n in M.PARAM_NAMES if not n.startswith("base"))

#: Ties in the pivoted QR are broken by this preference (earlier is kept): the tool offset
#: before the last joint's terms, d3 (the offset along J3's axis) before d2, beta only on J2.
PREFERENCE: tuple[str, ...] = (
    "tool.x",
    "tool.y",
    "tool.z",
    "J3.dd",
    "J2.dbeta",
    *(f"J{i}.{t}" for i in range(1, 7) for t in ("dtheta", "da", "dalpha", "dd")),
    *(f"J{i}.dbeta" for i in range(1, 7)),
)

_HINTS: dict[frozenset[str], str] = {
    frozenset({"J2.dd", "J3.dd"}): "d2 and d3 act along the parallel J2 and J3 axes: only "
    "their sum is identifiable",
    frozenset({"J1.dtheta"}): "J1's zero turns the whole arm about the J1 axis, like turning "
    "every artefact: it is part of the base gauge (set by the datum fit)",
    frozenset({"J1.dd"}): "d1 lifts the whole arm along the J1 axis, like lifting every "
    "artefact: it is part of the base gauge (set by the datum fit)",
}


class CalibrationError(AracmmError):
    """The touches cannot give a trustworthy calibration (one line says why and what to do)."""


@dataclass(frozen=True)
class Touches:
    """Probe triggers: ``artefact`` ``(M,)`` int (index into the artefacts), ``q`` ``(M, 6)``
    the joint angles at each trigger (rad, from the latched step counts) and ``dirs``
    ``(M, 6)`` the direction each joint was last driven in then (+1, -1, 0 unknown; None: all
    unknown), which tells the joints' play from their zeros (:mod:`aracmm.calibration.model`).
    ``sigma_mm`` ``(M,)`` each touch's own standard deviation along the normal (mm; None: all
    the same, :func:`identify`'s ``noise_mm``): a touch is weighted by ``noise_mm / sigma``
    (:func:`touch_sigma_mm` makes it from the step states bracketing each contact)."""

    artefact: NDArray[np.int64]
    q: F64
    dirs: F64 | None = None
    sigma_mm: F64 | None = None

    def __post_init__(self) -> None:
        a = np.asarray(self.artefact, dtype=np.int64).reshape(-1)
        q = np.asarray(self.q, dtype=float).reshape(-1, 6)
        if a.shape[0] != q.shape[0]:
            raise ValueError(f"{a.shape[0]} artefact indices for {q.shape[0]} joint vectors")
        d = np.zeros_like(q) if self.dirs is None else np.asarray(self.dirs, dtype=float)
        d = d.reshape(-1, 6)
        if d.shape != q.shape or not np.all(np.isin(d, (-1.0, 0.0, 1.0))):
            raise ValueError(f"dirs must be {q.shape[0]} rows of 6 values in -1, 0, +1")
        object.__setattr__(self, "artefact", a)
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "dirs", d)
        if self.sigma_mm is not None:
            sg = np.asarray(self.sigma_mm, dtype=float).reshape(-1)
            if sg.shape[0] != q.shape[0] or not np.all(np.isfinite(sg) & (sg > 0)):
                raise ValueError(f"sigma_mm must be {q.shape[0]} positive finite values (mm)")
            object.__setattr__(self, "sigma_mm", sg)

    def __len__(self) -> int:
        return int(self.artefact.shape[0])

    def take(self, keep: ArrayLike) -> Touches:
        """The touches selected by ``keep`` (a mask or indices)."""
        k = np.asarray(keep)
        assert self.dirs is not None
        sg = None if self.sigma_mm is None else self.sigma_mm[k]
        return Touches(self.artefact[k], self.q[k], self.dirs[k], sg)

    def alike(self) -> Touches:
        """These touches without their own standard deviations (every one weighted alike)."""
        return Touches(self.artefact, self.q, self.dirs)

    def weights(self, noise_mm: float) -> F64:
        """``(M,)`` each touch's weight in the fit: ``noise_mm / sigma_mm`` (all 1 without
        ``sigma_mm``)."""
        if self.sigma_mm is None:
            return np.ones(len(self))
        return np.asarray(noise_mm / self.sigma_mm, dtype=float)


@dataclass(frozen=True)
class Artefacts:
    """Reference spheres: ``radius_mm`` ``(K,)``; ``nominal_mm`` ``(K, 3)`` where they were
    placed in the world (the datum for the base fit; None: keep the base); ``bars`` pairs
    ``(a, b, length_mm)``: spheres a and b at a calibrated centre distance."""

    radius_mm: F64
    nominal_mm: F64 | None = None
    bars: tuple[tuple[int, int, float], ...] = ()

    def __post_init__(self) -> None:
        r = np.atleast_1d(np.asarray(self.radius_mm, dtype=float))
        object.__setattr__(self, "radius_mm", r)
        if self.nominal_mm is not None:
            c = np.asarray(self.nominal_mm, dtype=float).reshape(-1, 3)
            if c.shape[0] != r.shape[0]:
                raise ValueError(f"{c.shape[0]} nominal centres for {r.shape[0]} spheres")
            object.__setattr__(self, "nominal_mm", c)
        bars = tuple((int(a), int(b), float(length)) for a, b, length in self.bars)
        for a, b, _ in bars:
            if not (0 <= a < r.shape[0] and 0 <= b < r.shape[0]) or a == b:
                raise ValueError(f"ball bar ({a}, {b}) must join two different spheres")
        object.__setattr__(self, "bars", bars)

    @property
    def count(self) -> int:
        return int(self.radius_mm.shape[0])


@dataclass(frozen=True)
class CalibrationResult:
    """What :func:`identify` found. Lengths mm, angles rad (degrees in :meth:`to_dict`).

    ``identified`` names the estimated parameters, ``estimate``/``std`` their corrections and
    standard deviations (``sigma^2 (J^T J)^-1``, sigma from the residuals with ``dof`` degrees of
    freedom), ``dropped`` the parameters left at their start value with the reason.
    ``condition`` is the condition number of the column-scaled Jacobian of every unknown (the
    kept parameters, the centres, the probe radius if fitted). ``residuals_mm`` per touch
    (``|p - c| - (R + r)``), ``outliers`` the indices of touches left out of the final fit.
    """

    params: M.CalibrationParams
    identified: tuple[str, ...]
    estimate: F64
    std: F64
    covariance: F64
    dropped: tuple[tuple[str, str], ...]
    centres_mm: F64
    centre_std_mm: F64
    probe_radius_mm: float
    probe_radius_std_mm: float
    residuals_mm: F64
    outliers: NDArray[np.int64]
    condition: float
    sigma_mm: float
    dof: int
    datum_rms_mm: float
    bar_errors_mm: F64 = field(default_factory=lambda: np.zeros(0))

    @property
    def rms_mm(self) -> float:
        keep = np.ones(self.residuals_mm.shape[0], dtype=bool)
        keep[self.outliers] = False
        return float(np.sqrt(np.mean(self.residuals_mm[keep] ** 2)))

    @property
    def max_mm(self) -> float:
        keep = np.ones(self.residuals_mm.shape[0], dtype=bool)
        keep[self.outliers] = False
        return float(np.max(np.abs(self.residuals_mm[keep])))

    def to_dict(self) -> dict[str, Any]:
        def human(name: str, v: float) -> float:
            return math.degrees(v) if M.IS_ANGLE[M.param_index(name)] else v

        return {
            "params": self.params.to_dict(),
            "identified": [
                {
                    "name": n,
                    "unit": "deg" if M.IS_ANGLE[M.param_index(n)] else "mm",
                    "estimate": human(n, float(e)),
                    "std": human(n, float(s)),
                }
                for n, e, s in zip(self.identified, self.estimate, self.std, strict=True)
            ],
            "dropped": [{"name": n, "reason": r} for n, r in self.dropped],
            "centres_mm": self.centres_mm.tolist(),
            "centre_std_mm": self.centre_std_mm.tolist(),
            "probe_radius_mm": self.probe_radius_mm,
            "probe_radius_std_mm": self.probe_radius_std_mm,
            "condition": self.condition,
            "sigma_mm": self.sigma_mm,
            "rms_mm": self.rms_mm,
            "max_mm": self.max_mm,
            "dof": self.dof,
            "touches": int(self.residuals_mm.shape[0]),
            "outliers": self.outliers.tolist(),
            "datum_rms_mm": self.datum_rms_mm,
            "bar_errors_mm": self.bar_errors_mm.tolist(),
        }


# --------------------------------------------------------------------------------------------
# parameter scales and subset selection


def param_scales(kin: K.Kinematics, names: Sequence[str]) -> F64:
    """Column scales that make parameters comparable: 1 for a length (mm), the characteristic
    length for an angle (the mm it moves a point that far away, per rad)."""
    length = kin.characteristic_length_mm
    return np.array([length if M.IS_ANGLE[M.param_index(n)] else 1.0 for n in names])


def _project_out(a: F64, nuisance: F64) -> F64:
    """``a`` minus its least-squares projection onto the span of ``nuisance``'s columns."""
    if nuisance.shape[1] == 0:
        return a
    qn, _ = np.linalg.qr(nuisance)
    return a - qn @ (qn.T @ a)


def select_subset(
    jac: F64,
    names: Sequence[str],
    *,
    nuisance: F64 | None = None,
    rel_tol: float = 1e-9,
) -> tuple[list[int], list[tuple[str, str]]]:
    """Identifiable columns of a column-scaled Jacobian ``jac`` ``(n, P)``, after removing the
    ``nuisance`` columns' span (the artefact centres: they are always estimated).

    QR without reordering in the order of :data:`PREFERENCE` (then ``names`` order): a column
    is kept when its part independent of the columns kept before it is at least ``rel_tol``
    times its own norm and ``rel_tol`` times the largest column's, else it is dropped. With
    exact redundancies (the structural ones, below 1e-12) this keeps the preferred member of
    each redundant group, e.g. the tool offset rather than the last link's terms. Returns the
    kept indices (in ``names`` order) and ``(name, reason)`` for each dropped one; the reason
    names the kept parameters it acts like.
    """
    a = _project_out(jac, nuisance if nuisance is not None else np.zeros((jac.shape[0], 0)))
    pref: dict[str, int] = {}
    for i, n in enumerate(PREFERENCE):
        pref.setdefault(n, i)
    order = sorted(range(len(names)), key=lambda c: (pref.get(names[c], len(pref)), c))
    norms = np.linalg.norm(a, axis=0)
    top = float(norms.max()) if norms.size else 0.0
    kept: list[int] = []
    basis = np.zeros((a.shape[0], 0))
    remaining = []
    for j in order:
        col = a[:, j]
        resid = col - basis @ (basis.T @ col)
        resid = resid - basis @ (basis.T @ resid)  # twice is enough (Kahan)
        rn = float(np.linalg.norm(resid))
        if rn > rel_tol * norms[j] and rn > rel_tol * top:
            kept.append(j)
            basis = np.column_stack([basis, resid / rn])
        else:
            remaining.append(j)
    dropped = []
    kb = a[:, kept]
    for j in remaining:
        dropped.append((names[j], _reason(a[:, j], kb, [names[k] for k in kept], names[j])))
    return sorted(kept), dropped


def _reason(col: F64, basis: F64, kept_names: list[str], name: str) -> str:
    norm = float(np.linalg.norm(col))
    for group, text in _HINTS.items():
        if name in group:
            return text
    if norm < 1e-12:
        return "no effect on the ball centre in these configurations"
    if name.endswith("dbeta"):
        base = "beta is redundant where consecutive axes are not parallel (DH is complete there)"
    elif name.startswith("J6."):
        base = "the last link's terms only move the ball like the tool offset does"
    else:
        base = "indistinguishable from a combination of kept parameters"
    if basis.shape[1] == 0:
        return base
    coef, *_ = np.linalg.lstsq(basis, col, rcond=None)
    contrib = np.abs(coef) * np.linalg.norm(basis, axis=0) / norm
    order = np.argsort(-contrib)[:3]
    terms = ", ".join(f"{coef[i]:+.3g} {kept_names[i]}" for i in order if contrib[i] > 0.05)
    return f"{base} (acts like {terms})" if terms else base


# --------------------------------------------------------------------------------------------
# the least-squares problem


@dataclass(frozen=True)
class _Problem:
    kin: K.Kinematics
    start: M.CalibrationParams
    names: tuple[str, ...]
    idx: NDArray[np.intp]  # flattened parameter indices of names
    touches: Touches
    artefacts: Artefacts
    fit_radius: bool
    radius0: float
    bar_weight: float
    #: the prior's weight per unit of each parameter (``noise / prior sigma``), or None
    prior_mm: float | None = None
    noise_mm: float = 0.03

    @property
    def prior_weights(self) -> F64:
        """Per kept parameter: ``noise_mm / sigma`` (sigma: ``prior_mm`` for a length, the
        angle that moves a point at the characteristic length that far for an angle)."""
        if self.prior_mm is None:
            return np.zeros(0)
        return self.noise_mm / (self.prior_mm / param_scales(self.kin, self.names))

    @property
    def n_params(self) -> int:
        return len(self.names)

    def unpack(self, x: F64) -> tuple[M.CalibrationParams, F64, float]:
        k, n_c = self.n_params, 3 * self.artefacts.count
        v = self.start.vector()
        v[self.idx] = v[self.idx] + x[:k]
        centres = x[k : k + n_c].reshape(-1, 3)
        r = float(x[k + n_c]) if self.fit_radius else self.radius0
        return M.CalibrationParams.from_vector(v), centres, r

    def residuals(self, x: F64) -> F64:
        params, centres, r = self.unpack(x)
        p = M.ball(self.kin, params, self.touches.q, self.touches.dirs)
        a = self.touches.artefact
        d = np.linalg.norm(p - centres[a], axis=1) - (self.artefacts.radius_mm[a] + r)
        d = d * self.touches.weights(self.noise_mm)
        bars = [
            self.bar_weight * (np.linalg.norm(centres[i] - centres[j]) - length)
            for i, j, length in self.artefacts.bars
        ]
        prior = self.prior_weights * x[: self.n_params] if self.prior_mm is not None else d[:0]
        return np.concatenate([d, np.array(bars, dtype=float), prior])

    def jacobian(self, x: F64) -> F64:
        params, centres, _ = self.unpack(x)
        q, a, dirs = self.touches.q, self.touches.artefact, self.touches.dirs
        m, k, n_k = q.shape[0], self.n_params, self.artefacts.count
        jb = M.ball_jacobian(self.kin, params, q, dirs)[:, :, self.idx]  # (m, 3, k)
        p = M.ball(self.kin, params, q, dirs)
        u = p - centres[a]
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        n_b = len(self.artefacts.bars)
        out = np.zeros((m + n_b, x.shape[0]))
        out[:m, :k] = np.einsum("mi,mik->mk", u, jb)
        for c in range(3):
            out[np.arange(m), k + 3 * a + c] = -u[:, c]
        if self.fit_radius:
            out[:m, k + 3 * n_k] = -1.0
        out[:m] *= self.touches.weights(self.noise_mm)[:, None]
        for b, (i, j, _) in enumerate(self.artefacts.bars):
            w = centres[i] - centres[j]
            w = w / np.linalg.norm(w)
            out[m + b, k + 3 * i : k + 3 * i + 3] = self.bar_weight * w
            out[m + b, k + 3 * j : k + 3 * j + 3] = -self.bar_weight * w
        if self.prior_mm is not None:
            rows = np.zeros((k, x.shape[0]))
            rows[np.arange(k), np.arange(k)] = self.prior_weights
            out = np.vstack([out, rows])
        return out

    def scales(self) -> F64:
        s = [param_scales(self.kin, self.names), np.ones(3 * self.artefacts.count)]
        if self.fit_radius:
            s.append(np.ones(1))
        return np.concatenate(s)


def _condition(prob: _Problem, x: F64, scales: F64) -> float:
    """The condition number of ``prob``'s column-scaled Jacobian at ``x``."""
    sv = np.linalg.svd(prob.jacobian(x) * scales, compute_uv=False)
    return float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf


def _start_centres(kin: K.Kinematics, params: M.CalibrationParams, t: Touches, n: int) -> F64:
    p = M.ball(kin, params, t.q, t.dirs)
    out = np.empty((n, 3))
    for k in range(n):
        pts = p[t.artefact == k]
        try:
            out[k] = fit_sphere(pts).center
        except FitError:
            out[k] = pts.mean(axis=0)
    return out


def _kabsch(src: F64, dst: F64) -> F64:
    """``(4, 4)`` rigid transform minimising ``sum |T src - dst|^2``."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    h = (src - cs).T @ (dst - cd)
    u, _, vt = np.linalg.svd(h)
    dfix = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(vt.T @ u.T)))])
    r = vt.T @ dfix @ u.T
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = cd - r @ cs
    return out


def identify(
    kin: K.Kinematics,
    touches: Touches,
    artefacts: Artefacts,
    *,
    probe_radius_mm: float,
    start: M.CalibrationParams | None = None,
    candidates: Sequence[str] = DEFAULT_CANDIDATES,
    fit_probe_radius: bool = False,
    noise_mm: float = 0.03,
    bar_sigma_mm: float = 0.002,
    rel_tol: float = 1e-9,
    max_condition: float = 1e9,
    max_noise_factor: float = 4.0,
    outlier_sigmas: float = 5.0,
    max_outlier_fraction: float = 0.05,
    prior_mm: float | None = None,
) -> CalibrationResult:
    """Estimate the identifiable kinematic errors and every sphere centre from ``touches``.

    ``probe_radius_mm`` is the ball's effective radius (from qualification); with
    ``fit_probe_radius`` it is estimated too (needs a ball bar for the scale). ``start``
    (default nominal) is the linearisation point and the value of every parameter not
    identified. ``noise_mm`` is the expected scatter of one touch along the normal (probe
    repeatability plus the step resolution at the tip); the fit is refused when the robust
    residual scatter exceeds ``max_noise_factor`` times it, or when more than
    ``max_outlier_fraction`` of the touches are outliers (beyond ``outlier_sigmas`` robust
    sigmas): an artefact moved, the probe radius is wrong or the arm slipped.
    ``bar_sigma_mm`` is the ball bars' length uncertainty (the bar residuals' weight is
    ``noise_mm / bar_sigma_mm``). ``prior_mm`` (optional) is a prior on every estimated
    parameter: zero with that standard deviation (an angle's at the characteristic length),
    as pseudo-observations of weight ``noise_mm / sigma``: parameters the touches see only
    weakly stay near nominal instead of wandering on the noise (a MAP estimate).

    Steps: parameter subset by :func:`select_subset` at the start; least squares from the
    start (centres from a sphere fit of the start model's ball centres), then the robust
    ``soft_l1`` loss scaled by the residuals' MAD, then a plain least-squares refit without
    the outliers for the estimates and covariance; finally the datum fit of the base (see the
    module docstring) when ``artefacts.nominal_mm`` has 3 or more centres not on a line.
    """
    p0 = start if start is not None else M.CalibrationParams.nominal()
    n_k = artefacts.count
    if np.any(touches.artefact < 0) or np.any(touches.artefact >= n_k):
        raise ValueError(f"touch artefact indices must be in 0..{n_k - 1}")
    counts = np.bincount(touches.artefact, minlength=n_k)
    if np.any(counts < 4):
        k = int(np.argmin(counts))
        raise CalibrationError(
            f"too few touches: sphere {k} has {counts[k]}; each sphere needs at least 4 "
            "(plan at least one pose, 5 touches, per sphere)"
        )
    names_all = tuple(candidates)
    idx_all = np.array([M.param_index(n) for n in names_all], dtype=np.intp)
    prob_all = _Problem(
        kin,
        p0,
        names_all,
        idx_all,
        touches,
        artefacts,
        fit_probe_radius,
        probe_radius_mm,
        noise_mm / bar_sigma_mm,
        prior_mm,
        noise_mm,
    )
    prob = prob_all
    c0 = _start_centres(kin, p0, touches, n_k)
    x0 = np.concatenate(
        [np.zeros(len(names_all)), c0.ravel(), [probe_radius_mm] if fit_probe_radius else []]
    )
    jac0 = prob.jacobian(x0) * prob.scales()
    k_all = len(names_all)
    kept, dropped = select_subset(
        jac0[:, :k_all], names_all, nuisance=jac0[:, k_all:], rel_tol=rel_tol
    )
    names = tuple(names_all[i] for i in kept)
    prob = replace(prob_all, names=names, idx=idx_all[kept])
    n_unknown = len(names) + 3 * n_k + int(fit_probe_radius)
    n_res = len(touches) + len(artefacts.bars)
    if n_res <= n_unknown + 2:
        raise CalibrationError(
            f"too few touches: {len(touches)} touches for {n_unknown} unknowns; plan more poses"
        )
    x0 = np.concatenate([np.zeros(len(names)), c0.ravel(), x0[k_all + 3 * n_k :]])
    scales = prob.scales()
    # the condition of the poses themselves, every touch alike (the weights would multiply it
    # by up to their own spread, which says nothing about the poses)
    cond0 = _condition(replace(prob, touches=touches.alike()), x0, scales)
    if cond0 > max_condition:
        raise CalibrationError(
            f"ill-conditioned calibration (condition number {cond0:.3g} > {max_condition:g}):"
            " the poses do not tell the parameters apart; plan more varied poses"
        )
    kw: dict[str, Any] = {"jac": prob.jacobian, "x_scale": 1.0 / scales, "method": "trf"}
    sol = least_squares(prob.residuals, x0, xtol=1e-12, ftol=1e-12, gtol=1e-12, **kw)
    # the redundancies of the nominal geometry can weaken at the estimate (e.g. the ball off
    # the J6 axis makes J5's offsets observable): select again there and refit if it changed
    x_all = np.concatenate([np.zeros(k_all), sol.x[len(names) :]])
    x_all[np.asarray(kept, dtype=np.intp)] = sol.x[: len(names)]
    jac1 = prob_all.jacobian(x_all) * prob_all.scales()
    kept2, dropped2 = select_subset(
        jac1[:, :k_all], names_all, nuisance=jac1[:, k_all:], rel_tol=rel_tol
    )
    if kept2 != kept:
        kept, dropped = kept2, dropped2
        names = tuple(names_all[i] for i in kept)
        prob = replace(prob_all, names=names, idx=idx_all[kept])
        scales = prob.scales()
        x1 = np.concatenate([x_all[np.asarray(kept, dtype=np.intp)], x_all[k_all:]])
        kw = {"jac": prob.jacobian, "x_scale": 1.0 / scales, "method": "trf"}
        sol = least_squares(prob.residuals, x1, xtol=1e-12, ftol=1e-12, gtol=1e-12, **kw)
    r = sol.fun[: len(touches)]
    mad = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    scale = max(mad, 1e-6)
    sol = least_squares(
        prob.residuals, sol.x, loss="soft_l1", f_scale=2.0 * scale, xtol=1e-12, ftol=1e-12, **kw
    )
    r = sol.fun[: len(touches)]
    mad = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-9)
    outliers = np.nonzero(np.abs(r) > outlier_sigmas * mad)[0]
    worst = _worst_artefact(r, touches.artefact, n_k)
    if mad > max_noise_factor * noise_mm:
        raise CalibrationError(
            f"the touches scatter {mad:.4f} mm about the model"
            f"{'' if touches.sigma_mm is None else ' (weighted by their own sigma)'},"
            f" {mad / noise_mm:.1f} times the "
            f"expected {noise_mm:g} mm (worst: sphere {worst}): a sphere moved, the probe "
            "radius is wrong or the arm slipped; check them and measure again"
        )
    if outliers.size > max_outlier_fraction * len(touches):
        raise CalibrationError(
            f"{outliers.size} of {len(touches)} touches are outliers (worst: sphere {worst}):"
            " a sphere moved or the probe misfired; check them and measure again"
        )
    if outliers.size:
        keep = np.ones(len(touches), dtype=bool)
        keep[outliers] = False
        prob_in = replace(prob, touches=touches.take(keep))
    else:
        prob_in = prob
    kw = {**kw, "jac": prob_in.jacobian}  # the refit's own problem (without the outliers)
    sol = least_squares(prob_in.residuals, sol.x, xtol=1e-14, ftol=1e-14, gtol=1e-14, **kw)
    x = sol.x
    res_in = prob_in.residuals(x)
    dof = res_in.shape[0] - x.shape[0]
    sigma = float(np.sqrt(np.sum(res_in**2) / dof))
    js = prob_in.jacobian(x) * scales
    _, s_, vt = np.linalg.svd(js, full_matrices=False)
    cond = _condition(replace(prob_in, touches=prob_in.touches.alike()), x, scales)
    cov_s = (vt.T / s_**2) @ vt * sigma**2
    cov = cov_s * np.outer(scales, scales)
    std = np.sqrt(np.diag(cov))
    params, centres, radius = prob.unpack(x)
    k = len(names)
    datum = math.nan
    if artefacts.nominal_mm is not None and n_k >= 3:
        nom = artefacts.nominal_mm
        spread = np.linalg.svd(nom - nom.mean(axis=0), compute_uv=False)
        if spread[1] > 1.0:
            g = _kabsch(centres, nom)
            base = g @ M.base_transform(params)
            params = M.CalibrationParams(
                M.base_params_from_transform(base), params.joints, params.tool
            )
            centres = centres @ g[:3, :3].T + g[:3, 3]
            datum = float(np.sqrt(np.mean(np.sum((centres - nom) ** 2, axis=1))))
    bar_err = np.array(
        [np.linalg.norm(centres[i] - centres[j]) - length for i, j, length in artefacts.bars]
    )
    return CalibrationResult(
        params=params,
        identified=names,
        estimate=x[:k].copy(),
        std=std[:k],
        covariance=cov[:k, :k],
        dropped=tuple(dropped),
        centres_mm=centres,
        centre_std_mm=std[k : k + 3 * n_k].reshape(-1, 3),
        probe_radius_mm=radius,
        probe_radius_std_mm=float(std[-1]) if fit_probe_radius else 0.0,
        residuals_mm=prob.residuals(x)[: len(touches)] / touches.weights(noise_mm),
        outliers=outliers.astype(np.int64),
        condition=cond,
        sigma_mm=sigma,
        dof=int(dof),
        datum_rms_mm=datum,
        bar_errors_mm=bar_err,
    )


def _worst_artefact(r: F64, artefact: NDArray[np.int64], n: int) -> int:
    rms = [float(np.sqrt(np.mean(r[artefact == k] ** 2))) for k in range(n)]
    return int(np.argmax(rms))


# --------------------------------------------------------------------------------------------
# re-referencing after homing


@dataclass(frozen=True)
class RezeroResult:
    """:func:`rezero`'s answer: the updated ``params`` (only ``dtheta`` of ``joints`` changed),
    the change per re-identified joint ``delta_rad`` and its ``std_rad``, the scaled
    ``condition`` number, and the residuals (mm) before and after (``residuals_mm`` ``(M,)``
    each touch's after, less its target)."""

    params: M.CalibrationParams
    joints: tuple[int, ...]
    delta_rad: F64
    std_rad: F64
    condition: float
    rms_before_mm: float
    rms_mm: float
    residuals_mm: F64

    def to_dict(self) -> dict[str, Any]:
        return {
            "params": self.params.to_dict(),
            "joints": [j + 1 for j in self.joints],
            "delta_deg": np.degrees(self.delta_rad).tolist(),
            "std_deg": np.degrees(self.std_rad).tolist(),
            "condition": self.condition,
            "rms_before_mm": self.rms_before_mm,
            "rms_mm": self.rms_mm,
        }


def rezero(
    kin: K.Kinematics,
    params: M.CalibrationParams,
    touches: Touches,
    centres_mm: ArrayLike,
    radius_mm: ArrayLike,
    *,
    probe_radius_mm: float,
    joints: Sequence[int] = (0, 1, 2, 3, 4, 5),
    max_condition: float = 1e4,
    target_mm: ArrayLike | None = None,
) -> RezeroResult:
    """Re-identify only the joint zeros (``dtheta`` of ``joints``, 0-based) of a calibrated
    model from touches on spheres whose centres are known in the world (e.g. the reference
    sphere's centre from the calibration): homing repeats to a fraction of a degree, the
    geometry does not change. Everything else stays as in ``params``. Refused when the touches
    do not separate the zeros (condition number above ``max_condition``).

    ``target_mm`` ``(M,)``: the residual each touch should have (default 0). A re-reference
    that repeats the touches of the calibration passes what those touches measured then: the
    effects the model does not describe (backlash on the side the route leaves it, the arm's
    yield under the probe's force, the probe's lobing) are the same in both and cancel, and
    only the change of the zeros remains.

    ``touches.sigma_mm`` (if given) weights each touch by ``1 / sigma`` (a vernier touch's
    narrow bracket against an ordinary one's step); the residuals reported are unweighted."""
    centres = np.asarray(centres_mm, dtype=float).reshape(-1, 3)
    radius = np.broadcast_to(np.asarray(radius_mm, dtype=float), (centres.shape[0],))
    js = tuple(int(j) for j in joints)
    if len(touches) < len(js) + 2:
        raise CalibrationError(
            f"too few touches to re-zero {len(js)} joints: {len(touches)}; touch the reference"
            " sphere from a few different poses (5 touches each)"
        )
    idx = np.array([M.param_index(f"J{j + 1}.dtheta") for j in js], dtype=np.intp)
    v0 = params.vector()
    c = centres[touches.artefact]
    rr = radius[touches.artefact] + probe_radius_mm
    if target_mm is not None:
        target = np.asarray(target_mm, dtype=float).reshape(-1)
        if target.shape[0] != len(touches):
            raise CalibrationError(
                f"{len(touches)} touches for {target.shape[0]} reference residuals: the"
                " re-reference must repeat the calibration's reference poses"
            )
        rr = rr + target

    def unpack(x: F64) -> M.CalibrationParams:
        v = v0.copy()
        v[idx] += x
        return M.CalibrationParams.from_vector(v)

    q, dirs = touches.q, touches.dirs
    # weights 1 / sigma, scaled to a mean of one (the solution does not depend on the scale)
    sg = touches.sigma_mm
    w = np.ones(len(touches)) if sg is None else (1.0 / sg) / float(np.mean(1.0 / sg))

    def raw(x: F64) -> F64:
        return np.linalg.norm(M.ball(kin, unpack(x), q, dirs) - c, axis=1) - rr

    def fun(x: F64) -> F64:
        return w * raw(x)

    def jac(x: F64) -> F64:
        p_ = unpack(x)
        p = M.ball(kin, p_, q, dirs)
        u = (p - c) / np.linalg.norm(p - c, axis=1, keepdims=True)
        j = np.einsum("mi,mik->mk", u, M.ball_jacobian(kin, p_, q, dirs)[:, :, idx])
        return w[:, None] * j

    x0 = np.zeros(len(js))
    length = kin.characteristic_length_mm
    s0 = np.linalg.svd(jac(x0) * length, compute_uv=False)
    cond0 = float(s0[0] / s0[-1]) if s0[-1] > 0 else math.inf
    if cond0 > max_condition:
        raise CalibrationError(
            f"the touches do not separate the joint zeros (condition number {cond0:.3g}):"
            " touch the reference sphere with more varied probe orientations"
        )
    rms0 = float(np.sqrt(np.mean(raw(x0) ** 2)))
    sol = least_squares(fun, x0, jac=jac, xtol=1e-14, ftol=1e-14, gtol=1e-14)
    r = sol.fun
    dof = max(1, r.shape[0] - len(js))
    sigma2 = float(np.sum(r**2) / dof)
    j_ = jac(sol.x) * length
    _, s_, vt = np.linalg.svd(j_, full_matrices=False)
    cov = (vt.T / s_**2) @ vt * sigma2 * length**2
    return RezeroResult(
        params=unpack(sol.x),
        joints=js,
        delta_rad=sol.x.copy(),
        std_rad=np.sqrt(np.diag(cov)),
        condition=float(s_[0] / s_[-1]),
        rms_before_mm=rms0,
        rms_mm=float(np.sqrt(np.mean(raw(sol.x) ** 2))),
        residuals_mm=raw(sol.x),
    )


# --------------------------------------------------------------------------------------------
# validation


def heldout_errors(
    kin: K.Kinematics,
    params: M.CalibrationParams,
    reference: M.CalibrationParams,
    q: ArrayLike,
    *,
    align: bool = False,
) -> F64:
    """``(N,)`` distances (mm) between the ball centres of two models (e.g. identified and
    true) at ``(N, 6)`` joint angles; ``align`` first removes the best rigid motion between
    the two point sets (compare up to the base gauge when no datum fit was made)."""
    a = M.ball(kin, params, q)
    b = M.ball(kin, reference, q)
    if align:
        g = _kabsch(a, b)
        a = a @ g[:3, :3].T + g[:3, 3]
    return np.linalg.norm(a - b, axis=1)


def random_configurations(kin: K.Kinematics, n: int, seed: int, margin_rad: float = 0.05) -> F64:
    """``(n, 6)`` joint vectors drawn uniformly inside the limits (``margin_rad`` in from each
    end), seeded: held-out configurations for validation."""
    rng = np.random.default_rng(seed)
    return rng.uniform(kin.q_min + margin_rad, kin.q_max - margin_rad, size=(n, 6))
