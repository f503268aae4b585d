"""Rigid alignment of a scan onto its reference: Kabsch, principal-axes guesses, ICP, and the
search that finds the part by itself (:func:`icp` without a start: 48 starts, a trimmed ICP
from each, the poses found ranked by their :func:`cropped_residual`, the runner-up reported,
an ambiguous fit refused with :class:`AmbiguousAlignmentError`; ``docs/alignment.md``).

Transforms are ``(4, 4)`` ``ref_T_scan`` (reference-frame points = ``R @ scan + t``, mm); proper
rotations only (no scale, no reflection).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.compare.index import Closest, MeshIndex
from aracmm.compare.options import Backend, CompareInputError
from aracmm.compare.sampling import sample_surface
from aracmm.shapes import Mesh

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Alignment:
    """A rigid alignment of the scan onto the reference: ``transform`` ``(4, 4)`` is
    ``ref_T_scan`` (reference-frame points = ``R @ scan + t``), ``rms`` the RMS point-to-surface
    residual after alignment (mm; without the outliers the final polish left out),
    ``iterations`` (all runs together), ``converged`` and how it was started (``"given"`` or
    ``"principal-axes"``, the search).

    After a search: ``score``, the winner's cropped residual (mm, :func:`cropped_residual`),
    ``start_detail`` the start it came from, ``n_starts``, the distinct ``candidates`` ranked,
    and the runner-up (the best pose different from the winner): its cropped residual, its
    transform and how far apart the two put the scan (RMS over the scan points, mm)."""

    transform: F64
    rms: float
    iterations: int
    converged: bool
    start: str
    score: float | None = None
    start_detail: str | None = None
    n_starts: int = 1
    candidates: tuple[Candidate, ...] = ()
    runner_up_score: float | None = None
    runner_up_transform: F64 | None = None
    runner_up_distance_mm: float | None = None

    @property
    def ambiguous(self) -> bool:
        """Whether a different pose fits as well as the winner (see :func:`icp`)."""
        if self.runner_up_score is None or self.score is None:
            return False
        if not math.isfinite(self.score):
            return True
        return self.runner_up_score <= self.score * AMBIGUOUS_RATIO + AMBIGUOUS_MM


def kabsch(src: F64, dst: F64, weights: F64 | None = None) -> F64:
    """The proper rigid transform ``(4, 4)`` (rotation, no reflection, no scale) minimising
    ``sum w |R src + t - dst|^2``."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    ws = w / w.sum()
    cs = ws @ src
    cd = ws @ dst
    h = (src - cs).T @ ((dst - cd) * ws[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = cd - r @ cs
    return t


def apply_transform(t: F64, points: F64) -> F64:
    """``(N, 3)`` points moved by the ``(4, 4)`` transform."""
    return points @ t[:3, :3].T + t[:3, 3]


def principal_axes_guesses(points: F64, reference: Mesh, seed: int = 0) -> list[F64]:
    """The four proper rotations that map the scan's principal axes (and centroid) onto those of
    the reference surface (area-weighted samples): starting guesses for ICP."""
    ref_pts, _ = sample_surface(reference, density=max(1e-9, 20000.0 / reference.area), seed=seed)

    def axes(p: F64) -> tuple[F64, F64]:
        c = p.mean(axis=0)
        _, vec = np.linalg.eigh(np.cov((p - c).T))
        vec = vec[:, ::-1]  # major axis first
        if np.linalg.det(vec) < 0:
            vec[:, 2] = -vec[:, 2]
        return c, vec

    cs, a_s = axes(points)
    cr, a_r = axes(ref_pts)
    out = []
    for flip in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)):
        r = a_r @ np.diag(flip) @ a_s.T
        t = np.eye(4)
        t[:3, :3] = r
        t[:3, 3] = cr - r @ cs
        out.append(t)
    return out


#: Default share of the scan's points kept by the trimmed ICP of the search (the nearest ones).
TRIM = 0.9
#: Default number of turns about the approach direction per principal-axes start (360° / n).
TURNS = 12
#: Two poses whose scan points move by less than this RMS (mm) are the same pose.
SAME_POSE_MM = 1.0
#: Two different poses fit equally well when the runner-up's cropped residual is at most
#: ``best * AMBIGUOUS_RATIO + AMBIGUOUS_MM``.
AMBIGUOUS_RATIO = 1.25
AMBIGUOUS_MM = 0.002
#: Reference sampling density (per mm²) of the cropped residual that ranks the candidates.
SCORE_DENSITY = 1.0


class AmbiguousAlignmentError(CompareInputError):
    """Two different poses fit the reference equally well: the alignment is not guessed."""


@dataclass(frozen=True)
class Candidate:
    """One converged pose of the search: ``transform`` ``ref_T_scan`` (4, 4), its trimmed
    RMS point-to-surface residual and its cropped residual (mm, see :func:`cropped_residual`),
    and the start it came from."""

    transform: F64
    rms: float
    score: float
    start: str


def rotation_about(axis: ArrayLike, angle: float, centre: ArrayLike = (0.0, 0.0, 0.0)) -> F64:
    """The ``(4, 4)`` rotation by ``angle`` (rad) about the line through ``centre`` (mm) along
    ``axis`` (any length), Rodrigues' formula."""
    k = np.asarray(axis, dtype=np.float64).reshape(3)
    k = k / np.linalg.norm(k)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    r = np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx
    c = np.asarray(centre, dtype=np.float64).reshape(3)
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = c - r @ c
    return out


def start_poses(
    points: F64, reference: Mesh, approach: ArrayLike, turns: int = TURNS, seed: int = 0
) -> list[tuple[str, F64]]:
    """The starts of the search: each of the four proper principal-axes guesses (every sign
    combination of the axes that keeps a rotation proper: the scan's centroid on the
    reference's, its axes on the reference's), then turned about the approach direction (as
    that guess puts it in the reference frame) through the reference's centroid by
    ``k * 360° / turns``, ``k = 0 .. turns - 1``: a partial scan's axes need not be the
    part's. Labelled ``"principal-axes s1s2s3 turn A"`` (signs of the axes, A in degrees)."""
    p = np.asarray(points, dtype=np.float64)
    u = np.asarray(approach, dtype=np.float64).reshape(3)
    guesses = principal_axes_guesses(p, reference, seed)
    out = []
    for flip, g in zip(_FLIPS, guesses, strict=True):
        signs = "".join("+" if f > 0 else "-" for f in flip)
        centre = apply_transform(g, p.mean(axis=0)[None])[0]
        axis = g[:3, :3] @ u
        for k in range(max(1, turns)):
            ang = 2.0 * math.pi * k / max(1, turns)
            turn = rotation_about(axis, ang, centre)
            out.append((f"principal-axes {signs} turn {math.degrees(ang):g}", turn @ g))
    return out


_FLIPS = ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))


def pose_distance(a: F64, b: F64, points: F64) -> float:
    """RMS distance (mm) between the ``points`` ``(N, 3)`` moved by ``a`` and by ``b``."""
    d = apply_transform(a, points) - apply_transform(b, points)
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d))))


def same_fit(a: F64, b: F64, points: F64, index: MeshIndex, rms: float = 0.0) -> bool:
    """Whether ``ref_T_scan`` ``a`` and ``b`` are one fit: they put the scan ``points`` within
    :data:`SAME_POSE_MM` (RMS) of each other, or they differ by less than 2° of rotation and
    move the points only along the surface (the RMS of the motion along the reference's
    normals at ``a``, over the :data:`TRIM` share of the points it moves least, below
    ``max(0.1 mm, 3 x rms)``): a slide the data cannot see, such as
    along an extrusion, changes no comparison."""
    if pose_distance(a, b, points) <= SAME_POSE_MM:
        return True
    cos = (float(np.trace(a[:3, :3].T @ b[:3, :3])) - 1.0) / 2.0
    if math.degrees(math.acos(max(-1.0, min(1.0, cos)))) > 2.0:
        return False
    qa = apply_transform(a, points)
    d = apply_transform(b, points) - qa
    n = index.mesh.face_normals[index.closest(qa).face]
    along = np.abs(np.einsum("ij,ij->i", d, n))
    keep_n = max(1, math.ceil(TRIM * len(along)))  # points at an edge may see another face
    along = np.partition(along, keep_n - 1)[:keep_n]
    return float(np.sqrt(np.mean(along**2))) <= max(0.1, 3.0 * rms)


def centre_unseen(t: F64, points: F64, index: MeshIndex, approach: F64, ratio: float = 1e-4) -> F64:
    """``ref_T_scan`` ``t`` moved along a translation the scan cannot see, if there is one:
    the weakest direction of the point-to-plane problem at ``t`` over the points on faces
    that face the probe (``approach``, its direction in the scan's frame; a point at an edge
    that sees a side face does not count), when its eigenvalue is below ``ratio`` times the
    largest and it is mostly a translation; along it the scan's extent is centred on the
    reference's (the middle of one on the middle of the other). A top scan of an extrusion
    cannot fix its place along the length: this puts it in the middle instead of wherever the
    search left it (the caller polishes again, which undoes a move the data can see). ``t``
    itself (the same object) when every direction is seen."""
    q = apply_transform(t, points)
    n = index.mesh.face_normals[index.closest(q).face]
    facing = n @ -(t[:3, :3] @ approach) > 0.5
    if facing.sum() >= 6:
        q, n = q[facing], n[facing]
    m = q.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((q - m) ** 2, axis=1)))) or 1.0
    a = np.hstack([np.cross(q - m, n) / scale, n])
    w, v = np.linalg.eigh(a.T @ a)
    if w[0] > ratio * w[-1]:
        return t
    trans = v[3:, 0]
    if float(np.linalg.norm(trans)) < 0.9:
        return t
    d = trans / np.linalg.norm(trans)
    s = apply_transform(t, points) @ d
    r = index.mesh.vertices @ d
    shift = 0.5 * (float(r.min() + r.max()) - float(s.min() + s.max()))
    out = t.copy()
    out[:3, 3] += shift * d
    return out


def cropped_residual(
    points: F64,
    index: MeshIndex,
    approach: F64,
    *,
    crop: str = "auto",
    density: float = SCORE_DENSITY,
    seed: int = 0,
    scan_faces: NDArray[np.int64] | None = None,
    facing_min_cos: float = 0.0,
) -> float:
    """How well scan ``points`` ``(N, 3)`` (already in the reference frame; ``approach`` the
    probe's unit direction there) fit, in mm: the mean distance of the scan's points to the
    reference surface, plus the mean distance of the cropped reference samples (``density`` per mm²,
    facing the probe, inside the scan's footprint, not occluded; as in
    :func:`aracmm.compare.compare_scan`) to the scan's surface (``scan_faces``), or without
    faces, along the reference's normal to the nearest scan point (so that a point cloud's
    spacing adds no floor). A pose that puts the scan where the reference has nothing to
    compare is ``inf``. The second term tells a right pose from a wrong one that fits the
    scan's points as closely: the reference surface the scan should have seen must be near
    it."""
    from scipy.spatial import cKDTree

    from aracmm.compare.options import NoOverlapError
    from aracmm.compare.sampling import crop_samples

    try:
        samples, _ = crop_samples(
            index.mesh, index, points, approach, crop, density, seed, facing_min_cos
        )
    except (NoOverlapError, CompareInputError):
        return math.inf
    d_scan = index.closest(points).distance
    if scan_faces is not None and len(scan_faces):
        sub = "igl" if index.backend == "igl" else "numpy"
        d_ref = MeshIndex(Mesh(points, scan_faces), sub).closest(samples).distance  # type: ignore[arg-type]
    else:
        _, near = cKDTree(points).query(samples, workers=-1)
        normal = index.mesh.face_normals[index.closest(samples).face]
        d_ref = np.abs(np.einsum("ij,ij->i", points[near] - samples, normal))
    return float(np.mean(d_scan) + np.mean(d_ref))


def _icp_step(q: F64, c: Closest, normals: F64) -> F64:
    """One point-to-plane step: min sum(((R q + t) - c) . n)^2, linearised about the centroid;
    the least-squares solution has minimum norm, so directions the data cannot fix (sliding
    along a plane or an extrusion) are left alone."""
    n = normals[c.face]
    m = q.mean(axis=0)
    qc = q - m
    a = np.hstack([np.cross(qc, n), n])
    b = np.einsum("ij,ij->i", c.point - q, n)
    x, *_ = np.linalg.lstsq(a, b, rcond=1e-10)
    w, tr = x[:3], x[3:]
    ang = float(np.linalg.norm(w))
    out = rotation_about(w, ang) if ang > 0 else np.eye(4)
    out[:3, 3] = m + tr - out[:3, :3] @ m
    return out


#: The facing part of a reference, per approach direction rounded to a quarter (about 15°).
_FACING: dict[tuple[int, tuple[float, ...]], tuple[MeshIndex, NDArray[np.int64]] | None] = {}


def _facing_closest(index: MeshIndex, u_ref: F64, q: F64) -> Closest:
    """Closest points of ``q`` on the faces of the reference that face a probe travelling
    along ``u_ref`` (reference frame; ``n . -u_ref > 0``, the direction rounded to a quarter),
    face indices of the whole mesh; the whole mesh when no face faces it."""
    key = (id(index), tuple(float(v) for v in np.round(u_ref * 4.0) / 4.0))
    if key not in _FACING:
        if len(_FACING) > 256:
            _FACING.clear()
        mesh = index.mesh
        ids = np.flatnonzero((mesh.face_normals @ -u_ref > 0.0) & (mesh.face_areas > 0))
        sub = None
        if len(ids):
            backend: Backend = "igl" if index.backend == "igl" else "numpy"
            sub = (MeshIndex(Mesh(mesh.vertices, mesh.faces[ids]), backend), ids)
        _FACING[key] = sub
    entry = _FACING[key]
    if entry is None:
        return index.closest(q, presorted=True)
    sub_index, ids = entry
    c = sub_index.closest(q, presorted=True)
    return Closest(c.distance, ids[c.face], c.point)


def _run_icp(
    p: F64,
    index: MeshIndex,
    t0: F64,
    n_iter: int,
    tol: float,
    trim: float,
    approach: F64 | None = None,
) -> tuple[F64, float, int, bool]:
    """ICP from ``t0``: every iteration pairs the ``trim`` share of the points nearest the
    surface (all with ``trim=1``) with their closest surface points and takes a damped
    point-to-plane step (Levenberg-Marquardt: a step that does not lower the RMS
    point-to-surface residual is refused and the damping raised), so the residual never
    grows. With ``approach`` (the probe's direction in the scan's frame) a point is only paired
    with a face that faces the probe as the pose being tried puts it (a probe cannot touch the
    other side of a thin part: near a trailing edge the nearest face can be the underside).
    Returns the transform, the (trimmed) RMS residual, the iterations and whether it converged
    (the RMS dropped by no more than ``tol``, relative, or no step lowers it)."""
    normals = index.mesh.face_normals

    def evaluate(t: F64) -> tuple[float, F64, Closest]:
        q = apply_transform(t, p)
        if approach is None:
            c = index.closest(q, presorted=True)  # in the order given: only the speed differs
        else:
            c = _facing_closest(index, t[:3, :3] @ approach, q)
        keep_n = max(3, min(len(q), math.ceil(trim * len(q))))
        if keep_n < len(q):
            sel = np.argpartition(c.distance, keep_n - 1)[:keep_n]  # the nearest
            q = q[sel]
            c = Closest(c.distance[sel], c.face[sel], c.point[sel])
        return float(np.sqrt(np.mean(c.distance**2))), q, c

    t = t0.copy()
    rms, q, c = evaluate(t)
    lam = 1e-4
    for it in range(1, n_iter + 1):
        n = normals[c.face]
        m = q.mean(axis=0)
        a = np.hstack([np.cross(q - m, n), n])
        b = np.einsum("ij,ij->i", c.point - q, n)
        h = a.T @ a
        g = a.T @ b
        floor = 1e-9 * float(np.trace(h)) + 1e-12
        accepted = None
        for _ in range(10):
            x = np.linalg.solve(h + lam * np.diag(np.diag(h)) + floor * np.eye(6), g)
            step = rotation_about(x[:3], float(np.linalg.norm(x[:3]))) if x[:3].any() else np.eye(4)
            step[:3, 3] = m + x[3:] - step[:3, :3] @ m
            got = evaluate(step @ t)
            if got[0] < rms:
                accepted = (step @ t, got)
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if accepted is None:
            return t, rms, it, True
        prev = rms
        t, (rms, q, c) = accepted
        if prev - rms <= tol * (1.0 + rms):
            return t, rms, it, True
    return t, rms, n_iter, False


#: The polish keeps the points within ``max(OUTLIER_FACTOR x the trimmed RMS, OUTLIER_MM)``.
OUTLIER_FACTOR = 4.0
OUTLIER_MM = 5.0


def _polish(
    p: F64, index: MeshIndex, t0: F64, max_iter: int, tol: float
) -> tuple[F64, float, int, bool]:
    """The final ICP on every point but outliers (off the part: the table, a fixture): the
    points farther from the surface than ``max(OUTLIER_FACTOR x the trimmed RMS,
    OUTLIER_MM)``, chosen again after each run until the choice stays (at most 5 runs)."""
    keep_n = max(3, math.ceil(TRIM * len(p)))
    t = t0
    inliers = np.ones(len(p), dtype=bool)
    total = 0
    rms, ok = math.inf, False
    for _ in range(3):
        d = index.closest(apply_transform(t, p)).distance
        trimmed = float(np.sqrt(np.mean(np.partition(d, keep_n - 1)[:keep_n] ** 2)))
        now = d <= max(OUTLIER_FACTOR * trimmed, OUTLIER_MM)
        if now.sum() < 3:
            now = np.ones(len(p), dtype=bool)
        if total and np.array_equal(now, inliers):
            break
        inliers = now
        t, rms, it, ok = _run_icp(p[inliers], index, t, max_iter, tol, 1.0)
        total += it
    return t, rms, total, ok


def icp(
    points: ArrayLike,
    index: MeshIndex,
    init: ArrayLike | None = None,
    *,
    max_iter: int = 60,
    tol: float = 1e-9,
    seed: int = 0,
    approach: ArrayLike = (0.0, 0.0, -1.0),
    crop: str = "auto",
    scan_faces: ArrayLike | None = None,
    trim: float = TRIM,
    turns: int = TURNS,
    facing_min_cos: float = 0.0,
    refuse_ambiguous: bool = True,
) -> Alignment:
    """Rigid ICP of scan points ``(N, 3)`` onto the reference surface of ``index``.

    Every iteration pairs each point with its exact closest surface point and solves the best
    rigid motion point-to-plane (linearised, then made an exact rotation by Rodrigues'
    formula; point-to-point with :func:`kabsch` while far away). Proper rotations only: no
    scale, no reflection. It ends with a polish on every point but outliers (farther than
    ``max(4 x trimmed RMS, 0.5 mm)``, chosen again until the choice stays) until the RMS no
    longer drops by more than ``tol`` (relative).

    With ``init`` (``ref_T_scan``) it starts there and nowhere else (``start="given"``).
    Without, it searches: from every start of :func:`start_poses` (the four principal-axes
    guesses, each after ``turns`` turns of the scan about ``approach``, its probe direction
    in the scan's frame), 12 iterations of a *trimmed* ICP (the ``trim`` share of the points
    nearest the surface); the distinct results (not :func:`same_fit`; the 8 with the lowest
    cropped residual when there are more) are polished and ranked by their
    :func:`cropped_residual` (with ``crop``, ``scan_faces``,
    ``facing_min_cos``). The best wins; the runner-up, the best of the poses different from
    it, is reported. When it fits as well (``runner-up <= best * AMBIGUOUS_RATIO +
    AMBIGUOUS_MM``) the scan cannot tell them apart: :class:`AmbiguousAlignmentError` (unless
    ``refuse_ambiguous`` is False)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 3:
        raise CompareInputError("ICP needs at least 3 scan points")
    if not 0.0 < trim <= 1.0:
        raise CompareInputError(f"the trimmed share must be in (0, 1], got {trim:g}")
    if init is not None:
        t0 = np.asarray(init, dtype=np.float64).reshape(4, 4)
        check_rigid(t0)
        t, rms, it, ok = _polish(p, index, t0, max_iter, tol)
        return Alignment(t, rms, it, ok, "given")
    u = np.asarray(approach, dtype=np.float64).reshape(3)
    u = u / np.linalg.norm(u)
    faces = None if scan_faces is None else np.asarray(scan_faces, dtype=np.int64).reshape(-1, 3)
    # the short runs on at most 400 points spread over the scan (a stride through it)
    sub = p[:: max(1, len(p) // 400)]
    short = [
        (label, *_run_icp(sub, index, g, 12, 1e-6, trim, u))
        for label, g in start_poses(p, index.mesh, u, turns, seed)
    ]
    short.sort(key=lambda r: r[2])
    iterations = sum(r[3] for r in short)
    distinct: list[tuple[str, F64]] = []
    for label, t, rms, _, _ in short:
        if not any(same_fit(o, t, sub, index, rms) for _, o in distinct):
            distinct.append((label, t))
    if len(distinct) > 8:
        # many poses fit the points alike (a flat face fits turned any way): the 8 refined are
        # those whose cropped residual, on the short runs' points, is lowest
        def rough_score(t: F64) -> float:
            return cropped_residual(
                apply_transform(t, sub), index, t[:3, :3] @ u, crop=crop,
                density=SCORE_DENSITY / 4.0, seed=seed, facing_min_cos=facing_min_cos,
            )  # fmt: skip

        distinct.sort(key=lambda d: rough_score(d[1]))
    cands: list[Candidate] = []

    def scored(tt: F64) -> float:
        return cropped_residual(
            apply_transform(tt, p), index, tt[:3, :3] @ u, crop=crop, seed=seed,
            scan_faces=faces, facing_min_cos=facing_min_cos,
        )  # fmt: skip

    for label, t0 in distinct[:8]:
        t, rms, it, _ = _run_icp(sub, index, t0, 30, 1e-7, trim, u)
        iterations += it
        score = scored(t)
        # a slide the data cannot see is centred (see centre_unseen), kept if no worse: every
        # candidate alike, so that two poses are compared at their best
        moved = centre_unseen(t, sub, index, u)
        if moved is not t:
            t2, rms2, it2, _ = _run_icp(sub, index, moved, 30, 1e-7, trim, u)
            iterations += it2
            score2 = scored(t2)
            if score2 <= score:
                t, rms, score = t2, rms2, score2
        if any(same_fit(c.transform, t, p, index, max(rms, c.rms)) for c in cands):
            continue
        cands.append(Candidate(t, rms, score, label))
    cands.sort(key=lambda c: (c.score, c.rms))
    best = cands[0]
    if not math.isfinite(best.score):
        best = min(cands, key=lambda c: c.rms)
    runner = next((c for c in cands if c is not best), None)

    def finish(t0: F64) -> tuple[F64, float, int, bool, float]:
        """Polished on every point; a slide along what the data cannot see centred again."""
        t, rms, it, ok = _polish(p, index, t0, max_iter, tol)
        score = scored(t)
        t2 = centre_unseen(t, p, index, u)
        if t2 is not t:
            t2, rms2, it2, ok2 = _polish(p, index, t2, max_iter, tol)
            it += it2
            score2 = scored(t2)
            if same_fit(t, t2, p, index, max(rms, rms2)) and score2 <= score:
                t, rms, ok, score = t2, rms2, ok2, score2
        return t, rms, it, ok, score

    t, rms, it, ok, score = finish(best.transform)
    iterations += it
    if runner is not None:  # the runner-up finished alike, so that both are at their best
        rt, rrms, rit, _, rscore = finish(runner.transform)
        iterations += rit
        runner = Candidate(rt, rrms, rscore, runner.start)
    apart = None if runner is None else pose_distance(t, runner.transform, p)
    out = Alignment(
        t, rms, iterations, ok, "principal-axes", score=score,
        start_detail=best.start,
        n_starts=len(short), candidates=tuple(cands),
        runner_up_score=None if runner is None else runner.score,
        runner_up_transform=None if runner is None else runner.transform,
        runner_up_distance_mm=apart,
    )  # fmt: skip
    if refuse_ambiguous and out.ambiguous:
        assert runner is not None and out.runner_up_distance_mm is not None
        cos = (np.trace(t[:3, :3].T @ runner.transform[:3, :3]) - 1.0) / 2.0
        ang = math.degrees(math.acos(max(-1.0, min(1.0, float(cos)))))
        raise AmbiguousAlignmentError(
            f"two different poses fit equally well (cropped residual {out.score:.4f} and "
            f"{runner.score:.4f} mm; {out.runner_up_distance_mm:.1f} mm RMS and {ang:.1f} deg "
            "apart): the scan cannot tell them apart; give --init-transform near the right "
            "one or a part frame from datums (aracmm align)"
        )
    return out


def check_rigid(t: F64) -> None:
    """Raise :class:`CompareInputError` unless ``t`` ``(4, 4)`` is a rigid transform."""
    r = t[:3, :3]
    if not (
        np.isfinite(t).all()
        and np.allclose(r @ r.T, np.eye(3), atol=1e-6)
        and np.linalg.det(r) > 0
        and np.allclose(t[3], [0, 0, 0, 1])
    ):
        raise CompareInputError(
            "the initial transform must be rigid: a proper rotation (no scale, no reflection) "
            "and a translation, last row 0 0 0 1"
        )
