"""The batched Newton solver behind :func:`aracmm.calibration.model.ik` and
:func:`~aracmm.calibration.model.refine_ik` (internal; pure math, no I/O).

Everything is component-major (joints ``(6, M)``, frames ``(4 columns, 3, M)``, Jacobians
``(6 rows, 6 joints, M)``), so that every numpy operation streams over the M poses; what costs
is the number of passes over memory and numpy's trigonometry, so the joint angles' cosines and
sines are carried along and turned by each step (:func:`_turn`), the 6 x 6 systems are solved
in closed form by blocks about the wrist (:func:`_factor6`, :func:`_apply6`), each step is
corrected by its own second-order effect where that is safe (one iteration fewer, see
:func:`_newton`), converged rows leave the working set and the few slow ones of every chunk
are finished together (:func:`refine`). The 3 x 3 blocks are multiplied by ``np.einsum`` and
the adjugates and cross products written in place (fewer temporaries, fewer passes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm.kinematics.inverse import run_in_chunks

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Chain:
    """The calibrated chain without base and tool, split for speed: ``A_i = Rz(t_i) · C_i``
    with ``C_i = Tz(d) Tx(a) Rx(alpha) Ry(beta)`` constant; ``t_i = q_i + off_i``."""

    off: F64  # (6, 1)
    ct: F64  # (6, 4, 4): C_i transposed


def _chain_frames(ch: Chain, cs: F64) -> tuple[F64, F64, F64]:
    """Flange pose and joint axes of the chain (base at the identity) at the joint angles whose
    cosines and sines (of ``t_i``) are ``cs`` ``(2, 6, M)``.

    Returns the flange's columns ``(4, 3, M)`` (x, y, z axes and origin), the joint axes ``z``
    and their origins ``o`` ``(6, 3, M)``. Each link is a column rotation by the joint angle
    then one small gemm by the constant ``C_i``; the first one rotates the identity.
    """
    c, s = cs
    m = c.shape[1]
    z = np.empty((6, 3, m))
    o = np.empty((6, 3, m))
    rot = np.zeros((4, 3, m))
    rot[0, 0], rot[0, 1], rot[1, 0], rot[1, 1], rot[2, 2] = c[0], s[0], -s[0], c[0], 1.0
    z[0] = rot[2]
    o[0] = 0.0
    cols = (ch.ct[0] @ rot.reshape(4, -1)).reshape(4, 3, m)
    for i in range(1, 6):
        z[i] = cols[2]
        o[i] = cols[3]
        np.multiply(cols[0], c[i], out=rot[0])
        rot[0] += s[i] * cols[1]
        np.multiply(cols[1], c[i], out=rot[1])
        rot[1] -= s[i] * cols[0]
        rot[2:] = cols[2:]
        # columns of (T Rz) C: new_j = sum_k C[k, j] col_k
        cols = (ch.ct[i] @ rot.reshape(4, -1)).reshape(4, 3, m)
    return cols, z, o


#: Steps (rad) up to which :func:`_turn` sums the series rather than calling np.cos/np.sin.
SERIES_MAX_RAD = 0.03


def _turn(cs: F64, q: F64, off: F64, dq: F64) -> F64:
    """``(2, 6, M)`` cosines and sines of ``q + off + dq`` from ``cs`` those of ``q + off``: the
    angle sum with the series of ``dq`` (to 1e-19 below :data:`SERIES_MAX_RAD`),
    ``np.cos``/``np.sin`` for larger steps (numpy's trigonometry costs as much as a Newton
    step's arithmetic)."""
    x2 = dq * dq  # the series by Horner's rule, in place
    sd = x2 * (-1.0 / 42.0)
    cd = x2 * (-1.0 / 56.0)
    for k_s, k_c in ((20.0, 30.0), (6.0, 12.0)):
        sd += 1.0
        sd *= x2
        sd *= -1.0 / k_s
        cd += 1.0
        cd *= x2
        cd *= -1.0 / k_c
    sd += 1.0
    sd *= dq
    cd += 1.0
    cd *= x2
    cd *= -0.5
    cd += 1.0
    out = np.empty_like(cs)
    np.multiply(cs[0], cd, out=out[0])
    out[0] -= cs[1] * sd
    np.multiply(cs[1], cd, out=out[1])
    out[1] += cs[0] * sd
    big = np.nonzero(np.abs(dq) >= SERIES_MAX_RAD)
    if big[0].size:
        t = q[big] + off[big[0], 0] + dq[big]
        out[0][big], out[1][big] = np.cos(t), np.sin(t)
    return out


def _rot_err(r: F64, rd: F64) -> F64:
    """``(3, M)`` rotation vector of ``rd r^T`` (rad) for column stacks ``(3 axes, 3, M)``,
    exact (axis times angle) below 180 deg: the sine part is half the sum of the columns'
    cross products ``r_k x rd_k``, the cosine part half the trace ``sum r_k . rd_k`` less one."""
    v = np.empty((3, r.shape[2]))
    v[0] = np.sum(r[:, 1] * rd[:, 2] - r[:, 2] * rd[:, 1], axis=0)
    v[1] = np.sum(r[:, 2] * rd[:, 0] - r[:, 0] * rd[:, 2], axis=0)
    v[2] = np.sum(r[:, 0] * rd[:, 1] - r[:, 1] * rd[:, 0], axis=0)
    v *= 0.5
    sn = np.sqrt(np.sum(v * v, axis=0))
    cs = 0.5 * (np.sum(r * rd, axis=(0, 1)) - 1.0)
    x2 = sn * sn  # angle / sin(angle) by its series below 0.01 rad (to 1e-18), else arctan2
    scale = 1.0 + x2 * (1.0 / 6.0 + x2 * (3.0 / 40.0 + x2 * (5.0 / 112.0)))
    big = np.nonzero((sn >= 0.01) | (cs <= 0.0))[0]
    if big.size:
        sb = sn[big]
        scale[big] = np.where(sb > 1e-12, np.arctan2(sb, cs[big]) / np.maximum(sb, 1e-300), 1.0)
    v *= scale
    return v


def _cross(a: F64, b: F64) -> F64:
    """Cross products of vectors along axis 0 (``(3, ...)``, broadcast), into one new array
    (no temporaries the size of the result but one)."""
    a, b = np.broadcast_arrays(a, b)
    out = np.empty(a.shape)
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        np.multiply(a[j], b[k], out=out[i])
        out[i] -= a[k] * b[j]
    return out


def _inv3(m: F64) -> F64:
    """Inverses of ``(3, 3, M)`` matrices: the adjugate's rows are crossed column pairs."""
    return _inv3_det(m)[0]


def _inv3_det(m: F64) -> tuple[F64, F64]:
    """:func:`_inv3` and the determinants ``(M,)``."""
    out = np.empty(m.shape)
    c = m[:, 0], m[:, 1], m[:, 2]  # the columns (3, M)
    for r, (p, q) in enumerate(((c[1], c[2]), (c[2], c[0]), (c[0], c[1]))):
        for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            np.multiply(p[j], q[k], out=out[r, i])
            out[r, i] -= p[k] * q[j]
    det = np.einsum("km,km->m", c[0], out[0])
    out /= det
    return out, det


def _mm(a: F64, b: F64) -> F64:
    """``(3, 3, M) @ (3, 3, M)`` or ``(3, 3, M) @ (3, M)``."""
    if b.ndim == 2:
        return np.einsum("ikm,km->im", a, b)
    return np.einsum("ikm,kjm->ijm", a, b)


def _factor6(jac: F64, u: F64) -> tuple[F64, ...]:
    """The factors of :func:`_solve6`'s block solve of ``jac`` ``(6, 6, M)`` about ``p + u
    length`` (``u`` ``(3, M)``), for :func:`_apply6` to use on any number of right-hand
    sides: the wrist block's inverse ``dinv``, ``g = dinv W1``, the Schur complement's inverse,
    the moved linear rows' wrist block, ``u``, and the determinants of the wrist block and of
    the Schur complement ``(M,)`` (how far the row is from the wrist, and from the elbow and
    shoulder, singularities)."""
    w = jac[3:]
    a = jac[:3] + _cross(w, u[:, None])
    with np.errstate(divide="ignore", invalid="ignore"):
        dinv, det = _inv3_det(w[:, 3:])
        g = _mm(dinv, w[:, :3])
        sinv, det_s = _inv3_det(a[:, :3] - _mm(a[:, 3:], g))
    return dinv, g, sinv, a[:, 3:], u, det, det_s


def _apply6(fac: tuple[F64, ...], rhs: F64) -> F64:
    """``jac^-1 rhs`` ``(6, M)`` with the factors of :func:`_factor6`."""
    dinv, g, sinv, a2, u = fac[:5]
    with np.errstate(divide="ignore", invalid="ignore"):
        ev = rhs[:3] + _cross(rhs[3:], u)
        h = _mm(dinv, rhs[3:])
        x1 = _mm(sinv, ev - _mm(a2, h))
        return np.concatenate([x1, h - _mm(g, x1)])


def _solve6(jac: F64, rhs: F64, u: F64) -> F64:
    """Newton steps ``dq`` ``(6, M)`` with ``jac dq = rhs`` (component-major ``(6, 6, M)``,
    ``(6, M)``; rotation rows ``length`` times the joint axes), in closed form by blocks: the
    linear rows are moved to the point ``p + u length`` near the wrist (``u`` ``(3, M)``), where
    the wrist joints barely move it, and the wrist block ``D`` is eliminated (Schur
    complement; 3 x 3 inverses by adjugates). Not finite where ``D`` or the complement is
    exactly singular (the wrist singularity)."""
    return _apply6(_factor6(jac, u), rhs)


def _second_order(jac: F64, dq: F64, length: float) -> F64:
    """``(6, M)`` second-order part of the pose change of the step ``dq`` ``(6, M)`` (mm;
    rotation rows times ``length``) on the Jacobian ``jac`` ``(6, 6, M)``.

    The step is the product of the joints' screw motions at the current pose, joint 1
    outermost; with ``w_j = z_j dq_j`` and ``v_j = (z_j x (p - o_j)) dq_j`` (the Jacobian's
    columns times the step) and ``s_j = w_1 + ... + w_(j-1) + w_j / 2``, the point moves by
    ``sum v_j + sum s_j x v_j`` and the rotation vector is ``sum w_j + 1/2 sum s_j x w_j``
    (Baker-Campbell-Hausdorff) to second order; this returns the second sums.
    """
    x = jac * dq  # (6 rows, 6 joints, M): v_j, then w_j times length
    s = x[3:] * (0.5 / length)
    run = s[:, 0] + s[:, 0]
    for j in range(1, 6):  # the running sum (np.cumsum over this axis is slow)
        s[:, j] += run
        if j < 5:
            run += x[3:, j] * (1.0 / length)

    h = np.empty((6, dq.shape[1]))
    x2 = x.reshape(2, 3, 6, -1)
    for k, (a, b) in enumerate(((1, 2), (2, 0), (0, 1))):
        np.einsum("jm,kjm->km", s[a], x2[:, b], out=h[k::3])
        h[k::3] -= np.einsum("jm,kjm->km", s[b], x2[:, a])
    h[3:] *= 0.5
    return h


#: Plain Newton steps get :func:`_second_order`'s correction where they are below
#: ``SECOND_ORDER_MAX_RAD`` (the largest joint's) and the row is regular: the wrist block's
#: and the Schur complement's determinants above these fractions of ``length**3`` (about
#: ``|sin q5|`` and the wrist centre's distance from the J1 axis, and the elbow's bend, in
#: units of the arm). Elsewhere (far starts, near singularities: a few % of random poses) the
#: iteration is the plain damped Newton of before, which keeps the converged set the same.
SECOND_ORDER_MAX_RAD = 0.05
SECOND_ORDER_MIN_WRIST = 0.05
SECOND_ORDER_MIN_SCHUR = 0.005


@dataclass
class _Newton:
    """The working set of :func:`_newton` (component-major): batch rows ``idx``, flange
    targets ``tg`` ``(4, 3, m)``, the trial joints ``q`` and the best so far ``best``
    ``(6, m)`` with their cosines and sines ``cs``, ``csb`` ``(2, 6, m)``, the best's error
    ``err``, the damping ``lam``, the Jacobian ``jac`` ``(6, 6, m)`` and error ``rhs`` ``(6, m)``
    at ``best``."""

    idx: NDArray[np.intp]
    tg: F64
    q: F64
    cs: F64
    best: F64
    csb: F64
    err: F64
    lam: F64
    jac: F64
    rhs: F64

    @classmethod
    def start(cls, ch: Chain, idx: NDArray[np.intp], tg: F64, q0: F64) -> _Newton:
        m = idx.size
        th = q0 + ch.off
        cs = np.stack([np.cos(th), np.sin(th)])
        inf, z = np.full(m, np.inf), np.zeros(m)
        return cls(idx, tg, q0, cs, q0.copy(), cs.copy(), inf, z, np.zeros((6, 6, m)), q0 * 0)

    def take(self, sel: Any) -> _Newton:
        return _Newton(*(getattr(self, f)[..., sel] for f in self.__dataclass_fields__))


def _newton(
    ch: Chain,
    st: _Newton,
    its: range,
    length: float,
    tol_mm: float,
    max_iter: int,
    out_q: F64,
    out_err: F64,
) -> _Newton:
    """Iterations ``its`` of Newton with Levenberg-Marquardt fallback on the working set
    ``st``; rows that end (converged, or at iteration ``max_iter``) are written to ``out_q``
    ``(6, N)`` and ``out_err`` ``(N,)`` at ``st.idx``; returns the rows still going.

    Errors and steps are in mm (rotation rows times ``length``). A step that lowers the error
    is kept and the next one is a plain Newton step (``J dq = e``: quadratic convergence),
    less, on regular rows with small steps, ``J^-1`` of its second-order effect
    (:func:`_second_order`, with the same factors: cubic convergence, so that the calibrated
    arm is met to 1e-9 mm two steps from the nominal closed form's start, not three); a
    step that raises it is undone and retried with damping ``(J^T J + lam I) dq = J^T e``,
    ``lam`` growing tenfold each time (singular or far starts). Converged rows leave the
    working set as soon as they are an eighth of it (until then their step is zero).
    """
    for it in its:
        cols, z, o = _chain_frames(ch, st.cs)
        ep = st.tg[3] - cols[3]
        er = _rot_err(cols[:3], st.tg[:3])
        er *= length
        e = np.sqrt(np.einsum("im,im->m", ep, ep)) + np.sqrt(np.einsum("im,im->m", er, er))
        act = st.err > tol_mm
        better = (e < st.err) & act
        rej = act & ~better
        np.copyto(st.err, e, where=better)
        np.copyto(st.best, st.q, where=better)
        np.copyto(st.csb, st.cs, where=better)
        st.lam[better] = 0.0
        any_rej = bool(rej.any())
        if any_rej:
            st.lam[rej] = np.maximum(st.lam[rej] * 10.0, 1e-6)
        keep = st.err > tol_mm
        n_done = keep.size - int(np.count_nonzero(keep))
        if it == max_iter or n_done == keep.size:
            out_q[:, st.idx], out_err[st.idx] = st.best, st.err
            return st.take(slice(0, 0))
        p = cols[3]
        if 8 * n_done >= keep.size:
            done = ~keep
            out_q[:, st.idx[done]], out_err[st.idx[done]] = st.best[:, done], st.err[done]
            st = st.take(keep)
            z, o, p, ep, er, rej = (x[..., keep] for x in (z, o, p, ep, er, rej))
            keep = keep[keep]
            n_done = 0
        # the Jacobian and the error at the new best (the rejected rows keep theirs)
        d = p[None] - o
        jac = np.empty((6, 6, st.idx.size))
        jac[0] = z[:, 1] * d[:, 2] - z[:, 2] * d[:, 1]
        jac[1] = z[:, 2] * d[:, 0] - z[:, 0] * d[:, 2]
        jac[2] = z[:, 0] * d[:, 1] - z[:, 1] * d[:, 0]
        np.multiply(z.transpose(1, 0, 2), length, out=jac[3:])
        rhs = np.concatenate([ep, er])
        if any_rej:
            np.copyto(jac, st.jac, where=rej)
            np.copyto(rhs, st.rhs, where=rej)
        st.jac, st.rhs = jac, rhs
        fac = _factor6(jac, (o[4] - p) / length)
        dq = _apply6(fac, rhs)
        if n_done:
            dq[:, ~keep] = 0.0
        big = np.max(np.abs(dq), axis=0)  # NaN where the solve was singular
        # regular rows' plain Newton steps, less their second-order effect (the Chebyshev
        # method: cubic convergence; from the nominal start one step fewer)
        with np.errstate(invalid="ignore"):
            plain = (big < SECOND_ORDER_MAX_RAD) & (st.lam == 0.0)
            plain &= np.abs(fac[5]) > SECOND_ORDER_MIN_WRIST * length**3
            plain &= np.abs(fac[6]) > SECOND_ORDER_MIN_SCHUR * length**3
        if plain.any():
            corr = _apply6(fac, _second_order(jac, dq, length))
            if not plain.all():
                corr[:, ~plain] = 0.0
            dq -= corr
            big = np.max(np.abs(dq), axis=0)
        singular = ~np.isfinite(big) & (st.lam == 0.0)
        st.lam[singular] = 1e-9  # an exactly singular Jacobian: damp these rows
        damped = np.nonzero((st.lam > 0.0) & keep)[0]
        if damped.size:
            jd = np.transpose(jac[:, :, damped], (2, 0, 1))
            jt = np.swapaxes(jd, 1, 2)
            jtj = jt @ jd
            scale = np.trace(jtj, axis1=1, axis2=2)[:, None, None] / 6.0
            g = jt @ rhs[:, damped].T[..., None]
            a_ = jtj + (st.lam[damped, None, None] * scale) * np.eye(6)
            dq[:, damped] = np.linalg.solve(a_, g)[..., 0].T
            big[damped] = np.max(np.abs(dq[:, damped]), axis=0)
        dq *= np.minimum(1.0, 0.5 / np.maximum(big, 1e-300))
        st.q = st.best + dq
        st.cs = _turn(st.csb, st.best, ch.off, dq)
    done = st.err <= tol_mm
    out_q[:, st.idx[done]], out_err[st.idx[done]] = st.best[:, done], st.err[done]
    return st.take(~done)


#: Newton iterations run chunk by chunk; the few rows still going after them are gathered
#: from every chunk and finished together (a chunk of a few stragglers costs as much per
#: iteration as a full one).
_FIRST_ITERATIONS = 3
#: Rows per chunk (measured here: 8,192 a little faster than 4,096; 16,384 three times slower).
CHUNK = 8192


def refine(
    ch: Chain,
    flange: F64,
    pose_of: NDArray[np.intp] | None,
    q0: F64,
    length: float,
    tol_mm: float,
    max_iter: int,
    chunk: int,
) -> tuple[F64, NDArray[np.bool_], F64]:
    """Newton (:func:`_newton`) on flange targets ``flange[pose_of]`` ``(M, 4, 4)`` (``pose_of``
    None: all of ``flange``) from ``q0`` ``(6, M)``, in chunks on the threads of
    :func:`aracmm.kinematics.inverse.run_in_chunks`; returns the joints ``(6, M)``, the
    converged mask and the errors (mm)."""
    n = q0.shape[1]
    out_q = np.empty((6, n))
    out_err = np.empty(n)
    rest: list[_Newton] = []
    first = range(min(_FIRST_ITERATIONS, max_iter + 1))

    def work(s: int, e: int) -> None:
        t = flange[s:e] if pose_of is None else flange[pose_of[s:e]]
        tg = np.ascontiguousarray(np.transpose(t[:, :3, :], (2, 1, 0)))
        st = _Newton.start(ch, np.arange(s, e), tg, q0[:, s:e])
        st = _newton(ch, st, first, length, tol_mm, max_iter, out_q, out_err)
        if st.idx.size:
            rest.append(st)

    run_in_chunks(n, chunk, work)
    if rest:
        late = _Newton(
            *(
                np.concatenate([getattr(r, f) for r in rest], -1)
                for f in _Newton.__dataclass_fields__
            )
        )
        more = range(first.stop, max_iter + 1)

        def finish(s: int, e: int) -> None:
            _newton(ch, late.take(slice(s, e)), more, length, tol_mm, max_iter, out_q, out_err)

        run_in_chunks(late.idx.size, chunk, finish)
    return out_q, out_err <= tol_mm, out_err
