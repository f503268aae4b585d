"""Rigid alignment of a scan onto its reference: Kabsch, principal-axes guesses, ICP.

Transforms are ``(4, 4)`` ``ref_T_scan`` (reference-frame points = ``R @ scan + t``, mm); proper
rotations only (no scale, no reflection).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.compare.index import Closest, MeshIndex
from aracmm.compare.options import CompareInputError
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
AMBIGUOUS_MM = 0.01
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
    combination of the axes that keeps a proper rotation) after the scan is turned about its
    approach direction through its centroid by ``k * 360° / turns``, ``k = 0 .. turns - 1``.
    Labelled ``"principal-axes s1s2s3 turn A"`` (signs of the axes, A in degrees)."""
    p = np.asarray(points, dtype=np.float64)
    c = p.mean(axis=0)
    u = np.asarray(approach, dtype=np.float64).reshape(3)
    out = []
    for k in range(max(1, turns)):
        ang = 2.0 * math.pi * k / max(1, turns)
        turn = rotation_about(u, ang, c)
        guesses = principal_axes_guesses(apply_transform(turn, p), reference, seed)
        for flip, g in zip(_FLIPS, guesses, strict=True):
            signs = "".join("+" if f > 0 else "-" for f in flip)
            out.append((f"principal-axes {signs} turn {math.degrees(ang):g}", g @ turn))
    return out


_FLIPS = ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))


def pose_distance(a: F64, b: F64, points: F64) -> float:
    """RMS distance (mm) between the ``points`` ``(N, 3)`` moved by ``a`` and by ``b``."""
    d = apply_transform(a, points) - apply_transform(b, points)
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d))))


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
    probe's unit direction there) fit: the Chamfer distance of :func:`aracmm.compare.compare_scan`
    at ``density``, i.e. the mean distance of the scan points to the reference surface plus
    the mean distance of the cropped reference samples (facing the probe, inside the scan's
    footprint, not occluded) to the scan's surface (``scan_faces``) or points (mm). A pose
    that puts the scan where the reference has nothing to compare is ``inf``. The second
    term is what tells a right pose from a wrong one that fits the scan's points as closely:
    the reference surface the scan should have seen must be near it."""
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
        d_ref, _ = cKDTree(points).query(samples, workers=-1)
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


def _run_icp(
    p: F64, index: MeshIndex, t0: F64, n_iter: int, tol: float, trim: float
) -> tuple[F64, float, int, bool]:
    """ICP from ``t0``: every iteration uses the ``trim`` share of the points nearest the
    surface (all with ``trim=1``). Returns the transform, the (trimmed) RMS residual, the
    iterations and whether it converged (relative drop of the RMS below ``tol``)."""
    normals = index.mesh.face_normals
    diag = float(np.linalg.norm(index.mesh.bounds[1] - index.mesh.bounds[0]))
    keep_n = max(3, min(len(p), math.ceil(trim * len(p))))
    t = t0.copy()
    prev = math.inf
    rms = math.inf
    for it in range(1, n_iter + 1):
        q = apply_transform(t, p)
        c = index.closest(q)
        if keep_n < len(p):
            sel = np.argpartition(c.distance, keep_n - 1)[:keep_n]
            q = q[sel]
            c = Closest(c.distance[sel], c.face[sel], c.point[sel])
        rms = float(np.sqrt(np.mean(c.distance**2)))
        if prev - rms <= tol * (1.0 + rms):
            return t, rms, it, True
        prev = rms
        # a point-to-point (Kabsch) step far from the surface, point-to-plane close to it
        t = (kabsch(q, c.point) if rms > 0.1 * diag else _icp_step(q, c, normals)) @ t
    d = index.closest(apply_transform(t, p)).distance
    if keep_n < len(p):
        d = np.partition(d, keep_n - 1)[:keep_n]
    return t, float(np.sqrt(np.mean(d**2))), n_iter, False


def _polish(
    p: F64, index: MeshIndex, t0: F64, max_iter: int, tol: float
) -> tuple[F64, float, int, bool]:
    """The final ICP on every point except outliers: points farther from the surface than
    ``max(5 x the trimmed RMS, 0.5 mm)`` at the start (off the part: the table, a fixture)."""
    d = index.closest(apply_transform(t0, p)).distance
    keep_n = max(3, math.ceil(TRIM * len(p)))
    trimmed = np.sqrt(np.mean(np.partition(d, keep_n - 1)[:keep_n] ** 2))
    inliers = d <= max(5.0 * float(trimmed), 0.5)
    q = p[inliers] if inliers.sum() >= 3 else p
    return _run_icp(q, index, t0, max_iter, tol, 1.0)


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
    ``max(5 x trimmed RMS, 0.5 mm)``) until the RMS no longer drops by more than ``tol``
    (relative).

    With ``init`` (``ref_T_scan``) it starts there and nowhere else (``start="given"``).
    Without, it searches: from every start of :func:`start_poses` (the four principal-axes
    guesses, each after ``turns`` turns of the scan about ``approach``, its probe direction
    in the scan's frame), 12 iterations of a *trimmed* ICP (the ``trim`` share of the points
    nearest the surface); the distinct results (more than :data:`SAME_POSE_MM` apart) are
    polished and ranked by their :func:`cropped_residual` (with ``crop``, ``scan_faces``,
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
        (label, *_run_icp(sub, index, g, 12, 1e-6, trim))
        for label, g in start_poses(p, index.mesh, u, turns, seed)
    ]
    short.sort(key=lambda r: r[2])
    iterations = sum(r[3] for r in short)
    distinct: list[tuple[str, F64]] = []
    for label, t, _, _, _ in short:
        if all(pose_distance(t, o, p) > SAME_POSE_MM for _, o in distinct):
            distinct.append((label, t))
    cands: list[Candidate] = []
    for label, t0 in distinct[:8]:
        t, rms, it, _ = _polish(p, index, t0, max_iter, tol)
        iterations += it
        if any(pose_distance(t, c.transform, p) <= SAME_POSE_MM for c in cands):
            continue
        score = cropped_residual(
            apply_transform(t, p), index, t[:3, :3] @ u, crop=crop, seed=seed,
            scan_faces=faces, facing_min_cos=facing_min_cos,
        )  # fmt: skip
        cands.append(Candidate(t, rms, score, label))
    cands.sort(key=lambda c: (c.score, c.rms))
    best = cands[0]
    if not math.isfinite(best.score):
        best = min(cands, key=lambda c: c.rms)
    runner = next((c for c in cands if c is not best), None)
    apart = None if runner is None else pose_distance(best.transform, runner.transform, p)
    t, rms, it, ok = _polish(p, index, best.transform, max_iter, tol)
    iterations += it
    out = Alignment(
        t, rms, iterations, ok, "principal-axes", score=best.score, start_detail=best.start,
        n_starts=len(short), candidates=tuple(cands),
        runner_up_score=None if runner is None else runner.score,
        runner_up_transform=None if runner is None else runner.transform,
        runner_up_distance_mm=apart,
    )  # fmt: skip
    if refuse_ambiguous and out.ambiguous:
        assert runner is not None and out.runner_up_distance_mm is not None
        ang = math.degrees(
            math.acos(
                max(
                    -1.0,
                    min(
                        1.0, (np.trace(best.transform[:3, :3].T @ runner.transform[:3, :3]) - 1) / 2
                    ),
                )
            )
        )
        raise AmbiguousAlignmentError(
            f"two different poses fit equally well (cropped residual {best.score:.4f} and "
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
