"""Calibration poses: candidates around reference spheres and an observability-driven choice.

Pure math, no I/O. A *pose* is one probe orientation and IK branch at which the probe touches
a sphere five times: at the pole (the sphere point facing the probe, approached along the
probe axis) and at four points ``ring_deg`` from the pole around it, each approached along the
sphere's normal, the probe's orientation unchanged. :func:`candidate_poses` lists every
orientation (tilt of the probe axis from straight down, its azimuth, a spin about the probe
axis) and branch that the nominal arm reaches for all five touches inside its limits (with a
margin) and away from singularities. :func:`select_poses` picks K of them by greedy
D-optimality: each step adds the candidate that most increases ``log det`` of the information
matrix of the column-scaled identification Jacobian with the sphere centres eliminated.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.calibration import identify as ident
from aracmm.calibration import model as M

F64 = NDArray[np.float64]

TOUCHES_PER_POSE = 5


@dataclass(frozen=True)
class Poses:
    """Calibration poses, ``P`` of them, five touches each (pole first).

    ``artefact`` ``(P,)`` the sphere; ``tilt_rad``, ``azimuth_rad``, ``spin_rad`` ``(P,)`` the
    probe orientation; ``branch`` ``(P,)`` the IK branch; ``normals`` ``(P, 5, 3)`` the sphere's
    unit normal at each touch (the approach direction is its opposite); ``touch_mm``
    ``(P, 5, 3)`` the touch points on the sphere; ``ball_poses`` ``(P, 5, 4, 4)`` the tool poses
    at contact (ball centre at ``c + (R + r) n``); ``joints`` ``(P, 5, 6)`` rad, the nominal
    arm's IK there; ``conditioning`` ``(P,)`` the worst :func:`aracmm.kinematics.inverse_condition`
    of the five.
    """

    artefact: NDArray[np.int64]
    tilt_rad: F64
    azimuth_rad: F64
    spin_rad: F64
    branch: NDArray[np.int64]
    normals: F64
    touch_mm: F64
    ball_poses: F64
    joints: F64
    conditioning: F64

    def __len__(self) -> int:
        return int(self.artefact.shape[0])

    def take(self, idx: ArrayLike) -> Poses:
        i = np.asarray(idx, dtype=np.intp)
        return Poses(*(np.asarray(getattr(self, f))[i] for f in self.__dataclass_fields__))

    @staticmethod
    def concat(parts: Sequence[Poses]) -> Poses:
        return Poses(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in Poses.__dataclass_fields__)
        )

    def touch_artefacts(self) -> NDArray[np.int64]:
        """``(5 P,)`` the sphere of every touch, in touch order."""
        return np.repeat(self.artefact, TOUCHES_PER_POSE)


def pose_normals(rotation: ArrayLike, ring_deg: float = 50.0) -> F64:
    """``(..., 5, 3)`` the sphere normals of a pose's five touches for tool rotations
    ``(..., 3, 3)``: the pole (against the probe axis, tool z) and four ``ring_deg`` from it
    towards tool x, y, -x, -y."""
    r = np.asarray(rotation, dtype=float)
    x_t, y_t, pole = r[..., :, 0], r[..., :, 1], -r[..., :, 2]
    ring = math.radians(ring_deg)
    return np.stack(
        [pole] + [math.cos(ring) * pole + math.sin(ring) * d for d in (x_t, y_t, -x_t, -y_t)],
        axis=-2,
    )


def candidate_poses(
    kin: K.Kinematics,
    centre_mm: ArrayLike,
    radius_mm: float,
    probe_radius_mm: float,
    *,
    artefact: int = 0,
    tilts_deg: Sequence[float] = (0.0, 12.0, 24.0, 35.0),
    azimuths: int = 8,
    spins_deg: Sequence[float] = (-120.0, -60.0, 0.0, 60.0, 120.0),
    ring_deg: float = 50.0,
    margin_deg: float = 5.0,
    min_conditioning: float = 0.02,
) -> Poses:
    """Every reachable calibration pose on one sphere (centre mm, world frame).

    The probe axis (tool z, the approach direction of the pole touch) is tilted ``tilts_deg``
    from straight down towards ``azimuths`` evenly spaced directions (one for tilt 0), the
    tool's x axis is the approach frame's (turned towards the J1 axis,
    :func:`aracmm.transforms.approach_poses`) spun by ``spins_deg`` about the probe axis; each
    orientation is tried on all 8 IK branches. A pose is kept when its five touches are inside
    the joint limits by ``margin_deg`` on the same branch and each has
    :func:`aracmm.kinematics.inverse_condition` of at least ``min_conditioning``.
    """
    c = np.asarray(centre_mm, dtype=float).reshape(3)
    reach = radius_mm + probe_radius_mm
    orient = []
    for tilt_deg in tilts_deg:
        n_az = 1 if tilt_deg == 0 else azimuths
        for k in range(n_az):
            for spin_deg in spins_deg:
                orient.append(
                    (math.radians(tilt_deg), 2 * math.pi * k / n_az, math.radians(spin_deg))
                )
    o = np.array(orient)
    tilt, az, spin = o[:, 0], o[:, 1], o[:, 2]
    axis = np.stack(
        [np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)], axis=1
    )  # probe axis: pointing from the probe into the sphere
    frame = tf.approach_poses(np.broadcast_to(c, axis.shape), axis)[:, :3, :3]
    spun = frame @ tf.rot_z(spin)  # spin about the tool z axis
    normals = pose_normals(spun, ring_deg)  # (O, 5, 3)
    n_o = o.shape[0]
    poses = np.broadcast_to(np.eye(4), (n_o, TOUCHES_PER_POSE, 4, 4)).copy()
    poses[:, :, :3, :3] = spun[:, None]
    poses[:, :, :3, 3] = c + reach * normals
    res = K.ik(kin, poses.reshape(-1, 4, 4), near=kin.q_rest)
    sol = res.solutions.reshape(n_o, TOUCHES_PER_POSE, K.N_BRANCHES, 6)
    valid = res.valid.reshape(n_o, TOUCHES_PER_POSE, K.N_BRANCHES)
    margin = math.radians(margin_deg)
    inside = np.all((sol >= kin.q_min + margin) & (sol <= kin.q_max - margin), axis=-1)  # (O, 5, 8)
    ok = np.all(valid & inside, axis=1)  # (O, 8)
    oi, bi = np.nonzero(ok)
    joints = sol[oi, :, bi]  # (P, 5, 6)
    cond = K.inverse_condition(kin, joints.reshape(-1, 6)).reshape(-1, TOUCHES_PER_POSE).min(1)
    # the five touches must be one smooth pose: no joint differs by more than 60 deg among them
    spread = np.ptp(joints, axis=1).max(axis=1)
    good = (cond >= min_conditioning) & (spread < math.radians(60.0))
    oi, bi, joints, cond = oi[good], bi[good], joints[good], cond[good]
    return Poses(
        artefact=np.full(oi.shape[0], artefact, dtype=np.int64),
        tilt_rad=tilt[oi],
        azimuth_rad=az[oi],
        spin_rad=spin[oi],
        branch=bi.astype(np.int64),
        normals=normals[oi],
        touch_mm=c + radius_mm * normals[oi],
        ball_poses=poses[oi],
        joints=joints,
        conditioning=cond,
    )


@dataclass(frozen=True)
class Selection:
    """:func:`select_poses`' answer: the chosen ``poses`` (in the order picked), their indices
    into the candidates, the parameters made observable (``names``), the D-criterion
    ``log_det`` per parameter after each pick, and the final scaled information's
    ``condition`` number (square root: that of the Jacobian) and O1 index
    (geometric mean of the singular values over the square root of the touch count)."""

    poses: Poses
    index: NDArray[np.intp]
    names: tuple[str, ...]
    log_det: F64
    condition: float
    o1: float


def _pose_blocks(
    kin: K.Kinematics,
    params: M.CalibrationParams,
    cand: Poses,
    idx: NDArray[np.intp],
    scales: F64,
) -> tuple[F64, F64]:
    """Per pose: the scaled parameter rows ``(P, 5, k)`` and the centre rows ``(P, 5, 3)``."""
    q = cand.joints.reshape(-1, 6)
    jb = M.ball_jacobian(kin, params, q)[:, :, idx] * scales  # (5P, 3, k)
    n = cand.normals.reshape(-1, 3)
    rows = np.einsum("mi,mik->mk", n, jb).reshape(len(cand), TOUCHES_PER_POSE, -1)
    return rows, -cand.normals


def observable_parameters(
    kin: K.Kinematics,
    cand: Poses,
    *,
    params: M.CalibrationParams | None = None,
    candidates: Sequence[str] = ident.DEFAULT_CANDIDATES,
    rel_tol: float = 1e-9,
) -> tuple[tuple[str, ...], list[tuple[str, str]]]:
    """The parameters that the candidate poses can identify (all of them together), by
    :func:`aracmm.calibration.identify.select_subset`, and the dropped ones with reasons."""
    p = params if params is not None else M.CalibrationParams.nominal()
    names = tuple(candidates)
    idx = np.array([M.param_index(n) for n in names], dtype=np.intp)
    rows, crow = _pose_blocks(kin, p, cand, idx, ident.param_scales(kin, names))
    n_k = int(cand.artefact.max()) + 1
    m = len(cand) * TOUCHES_PER_POSE
    cj = np.zeros((m, 3 * n_k))
    art = cand.touch_artefacts()
    for c in range(3):
        cj[np.arange(m), 3 * art + c] = crow.reshape(-1, 3)[:, c]
    kept, dropped = ident.select_subset(rows.reshape(m, -1), names, nuisance=cj, rel_tol=rel_tol)
    return tuple(names[i] for i in kept), dropped


def select_poses(
    kin: K.Kinematics,
    cand: Poses,
    count: int,
    *,
    names: Sequence[str] | None = None,
    params: M.CalibrationParams | None = None,
    first: Sequence[int] = (),
    min_per_artefact: int = 3,
) -> Selection:
    """Choose ``count`` poses among the candidates by greedy D-optimality.

    The information of a set of poses is ``sum_k (A_k - B_k C_k^-1 B_k^T)`` over the spheres k,
    with ``A = sum J_p^T J_p``, ``B = sum J_p^T J_c``, ``C = sum J_c^T J_c`` over their touches
    (``J_p`` the column-scaled rows of the ``names`` parameters, default
    :func:`observable_parameters`; ``J_c`` the centre's): the centres are unknowns too. A tiny
    ridge keeps ``log det`` finite until enough poses are in. ``first`` are forced picks; every
    sphere gets at least ``min_per_artefact`` poses (picked first, best for its sphere).
    """
    p = params if params is not None else M.CalibrationParams.nominal()
    if names is None:
        names, _ = observable_parameters(kin, cand, params=p)
    names = tuple(names)
    if not 0 < count <= len(cand):
        raise ValueError(f"cannot choose {count} poses from {len(cand)} candidates")
    idx = np.array([M.param_index(n) for n in names], dtype=np.intp)
    rows, crow = _pose_blocks(kin, p, cand, idx, ident.param_scales(kin, names))
    a_p = np.einsum("pti,ptj->pij", rows, rows)  # (P, k, k)
    b_p = np.einsum("pti,ptj->pij", rows, crow)  # (P, k, 3)
    c_p = np.einsum("pti,ptj->pij", crow, crow)  # (P, 3, 3)
    k = len(names)
    n_k = int(cand.artefact.max()) + 1
    a_s = np.zeros((n_k, k, k))
    b_s = np.zeros((n_k, k, 3))
    c_s = np.zeros((n_k, 3, 3))
    ridge = 1e-9 * float(np.mean(np.trace(a_p, axis1=1, axis2=2))) * np.eye(k)
    ridge_c = 1e-9 * np.eye(3)
    chosen: list[int] = []
    log_det = []
    avail = np.ones(len(cand), dtype=bool)

    def info(a: F64, b: F64, c: F64) -> F64:
        return a - b @ np.linalg.solve(c + ridge_c, np.swapaxes(b, -1, -2))

    def add(i: int) -> None:
        s = int(cand.artefact[i])
        a_s[s] += a_p[i]
        b_s[s] += b_p[i]
        c_s[s] += c_p[i]
        chosen.append(i)
        avail[i] = False
        total = ridge + info(a_s, b_s, c_s).sum(axis=0)
        log_det.append(float(np.linalg.slogdet(total)[1]) / k)

    for i in first:
        add(int(i))
    while len(chosen) < count:
        base = ridge + info(a_s, b_s, c_s).sum(axis=0)
        have = np.bincount(cand.artefact[chosen], minlength=n_k) if chosen else np.zeros(n_k)
        short = np.nonzero(have < min_per_artefact)[0]
        pool = avail & np.isin(cand.artefact, short) if short.size else avail
        if not pool.any():
            pool = avail
        cands = np.nonzero(pool)[0]
        s = cand.artefact[cands]
        # the information with candidate i added to its sphere's sums
        own_old = info(a_s[s], b_s[s], c_s[s])
        own_new = info(a_s[s] + a_p[cands], b_s[s] + b_p[cands], c_s[s] + c_p[cands])
        score = np.linalg.slogdet(base + own_new - own_old)[1]
        add(int(cands[int(np.argmax(score))]))
    total = info(a_s, b_s, c_s).sum(axis=0)
    ev = np.clip(np.linalg.eigvalsh(total), 0.0, None)
    sv = np.sqrt(ev)
    cond = float(sv[-1] / sv[0]) if sv[0] > 0 else math.inf
    m = len(chosen) * TOUCHES_PER_POSE
    o1 = float(np.exp(np.mean(np.log(np.maximum(sv, 1e-300)))) / math.sqrt(m))
    sel = np.array(chosen, dtype=np.intp)
    return Selection(cand.take(sel), sel, names, np.array(log_det), cond, o1)


@dataclass(frozen=True)
class Volume:
    """The part of the work volume a calibration covers: the azimuth (about the J1 axis),
    radius and height ranges of its artefacts, widened by a margin. Outside it the model
    extrapolates (docs/calibration.md, "Where the model holds")."""

    azimuth_deg: tuple[float, float]
    radius_mm: tuple[float, float]
    z_mm: tuple[float, float]

    def contains(self, points_mm: ArrayLike) -> NDArray[np.bool_]:
        p = np.atleast_2d(np.asarray(points_mm, dtype=float))
        az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
        rad = np.hypot(p[:, 0], p[:, 1])
        return np.asarray(
            (az >= self.azimuth_deg[0])
            & (az <= self.azimuth_deg[1])
            & (rad >= self.radius_mm[0])
            & (rad <= self.radius_mm[1])
            & (p[:, 2] >= self.z_mm[0])
            & (p[:, 2] <= self.z_mm[1])
        )

    def to_dict(self) -> dict[str, list[float]]:
        return {
            "azimuth_deg": [round(x, 1) for x in self.azimuth_deg],
            "radius_mm": [round(x, 1) for x in self.radius_mm],
            "z_mm": [round(x, 1) for x in self.z_mm],
        }


def calibrated_volume(
    centres_mm: ArrayLike, margin_mm: float = 30.0, margin_deg: float = 5.0
) -> Volume:
    """:class:`Volume` of artefact centres ``(K, 3)`` (base frame; azimuths in -180..180, so
    a layout must not straddle the arm's back)."""
    c = np.atleast_2d(np.asarray(centres_mm, dtype=float))
    az = np.degrees(np.arctan2(c[:, 1], c[:, 0]))
    rad = np.hypot(c[:, 0], c[:, 1])
    return Volume(
        (float(az.min() - margin_deg), float(az.max() + margin_deg)),
        (float(max(rad.min() - margin_mm, 0.0)), float(rad.max() + margin_mm)),
        (float(c[:, 2].min() - margin_mm), float(c[:, 2].max() + margin_mm)),
    )
