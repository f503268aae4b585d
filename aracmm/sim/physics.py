"""The simulated arm's physics: how far the real machine is from the model the host believes.

The host plans with the nominal model (``configs/ar3.toml``); the simulated board moves a "true"
arm that differs from it by the error sources below, each switchable and each with a documented
magnitude. Nothing here is told to the host: the measurement methods must cope with errors they
were not told about.

Terms, magnitudes of the ``realistic`` preset and the reasons for them: docs/simulator.md.

The ``ideal`` preset turns every term off except quantization.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import kinematics as K

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
INF = math.inf


@dataclass(frozen=True)
class ErrorModel:
    """Magnitudes of the simulated arm's error sources (see the module docstring)."""

    backlash_deg: tuple[float, ...] = (0.0,) * 6
    stiffness_nm_per_rad: tuple[float, ...] = (INF,) * 6
    trigger_force_n: float = 0.0
    pretravel_axial_mm: float = 0.0
    pretravel_lateral_mm: float = 0.0
    lobing_mm: float = 0.0
    trigger_noise_mm: float = 0.0
    trigger_delay_s: float = 0.0
    overtravel_mm: float = INF
    brake_decel_mm_s2: float = INF
    dh_sigma_mm: float = 0.0
    dh_sigma_deg: float = 0.0
    homing_jitter_steps: int = 0
    # as-built terms (all off in ``realistic``, so its arms stay what they were)
    zero_sigma_deg: float = 0.0
    twist_sigma_deg: float = 0.0
    j23_beta_deg: float = 0.0
    j3_axis_offset_mm: float = 0.0
    gravity_masses_kg: tuple[float, float] = (0.0, 0.0)

    def with_overrides(self, **kw: Any) -> ErrorModel:
        known = {f.name for f in fields(self)}
        bad = sorted(set(kw) - known)
        if bad:
            raise KeyError(bad[0])
        return replace(self, **kw)


PRESETS: dict[str, ErrorModel] = {
    "ideal": ErrorModel(),
    "realistic": ErrorModel(
        backlash_deg=(0.02, 0.02, 0.02, 0.04, 0.04, 0.04),
        stiffness_nm_per_rad=(3000.0, 4000.0, 2500.0, 600.0, 500.0, 400.0),
        trigger_force_n=0.6,
        pretravel_axial_mm=0.004,
        pretravel_lateral_mm=0.015,
        lobing_mm=0.006,
        trigger_noise_mm=0.002,
        trigger_delay_s=0.0005,
        overtravel_mm=2.0,
        brake_decel_mm_s2=400.0,
        dh_sigma_mm=0.15,
        dh_sigma_deg=0.03,
        homing_jitter_steps=2,
    ),
}
#: A hand-assembled AR3 (docs/simulator.md, "as-built"): the realistic terms, larger geometric
#: errors, J2 and J3 not parallel, the ~7 mm offset along J3's axis that CAD-derived models
#: have and the DH table leaves out, and the arm sagging under its own weight.
PRESETS["as-built"] = replace(
    PRESETS["realistic"],
    dh_sigma_mm=0.4,
    dh_sigma_deg=0.03,
    zero_sigma_deg=0.2,
    twist_sigma_deg=0.1,
    j23_beta_deg=0.1,
    j3_axis_offset_mm=7.0,
    gravity_masses_kg=(0.8, 0.6),
)

#: Standard gravity (m/s^2), along -z of the base frame.
G = 9.81


def perturbed_kinematics(kin: K.Kinematics, errors: ErrorModel, rng: np.random.Generator) -> Any:
    """The "true" arm's DH table: every length, twist and joint zero drawn around its nominal
    value (normal, sigma from ``errors``), then the as-built terms (extra joint-zero and twist
    scatter, the offset along J3's axis), drawn after the others so that a preset without
    them gives the same arm for the same seed as before they existed."""
    if errors.dh_sigma_mm == 0.0 and errors.dh_sigma_deg == 0.0:
        out = kin
    else:
        sd = math.radians(errors.dh_sigma_deg)
        out = replace(
            kin,
            theta_offset=kin.theta_offset + rng.normal(0.0, sd, 6),
            alpha=kin.alpha + rng.normal(0.0, sd, 6),
            d=kin.d + rng.normal(0.0, errors.dh_sigma_mm, 6),
            a=kin.a + rng.normal(0.0, errors.dh_sigma_mm, 6),
        )
    if errors.zero_sigma_deg:
        out = replace(
            out,
            theta_offset=out.theta_offset + rng.normal(0.0, math.radians(errors.zero_sigma_deg), 6),
        )
    if errors.twist_sigma_deg:
        out = replace(
            out, alpha=out.alpha + rng.normal(0.0, math.radians(errors.twist_sigma_deg), 6)
        )
    if errors.j3_axis_offset_mm:
        d = out.d.copy()
        d[2] += errors.j3_axis_offset_mm
        out = replace(out, d=d)
    return out


def _rot_y(angle: float) -> F64:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s, 0.0], [0.0, 1.0, 0.0, 0.0], [-s, 0.0, c, 0.0], [0, 0, 0, 1.0]])


class TrueArm:
    """The simulated arm's mechanics, driven by motor step counts.

    ``motor`` step counts (what the board counts) differ from the joints' real positions by
    the lost steps and the backlash state; the tip is placed by the perturbed true kinematics.
    """

    def __init__(
        self,
        kin: K.Kinematics,
        errors: ErrorModel,
        seed: int = 0,
        homing_seed: int | None = None,
    ) -> None:
        self.nominal = kin
        self.errors = errors
        self.rng = np.random.default_rng(seed)
        self.true_kin = perturbed_kinematics(kin, errors, self.rng)
        #: J2 and J3 not parallel: a turn about y of J2's frame, after its DH transform
        self.beta2 = 0.0
        if errors.j23_beta_deg:
            self.beta2 = math.radians(errors.j23_beta_deg) * float(self.rng.choice([-1.0, 1.0]))
        #: the homing jitter and the trigger noise come from a stream of their own: a real
        #: arm's switches land differently at every homing, in every process. ``homing_seed``
        #: makes the stream repeatable (tests, the reproduction); None draws a fresh one.
        self.noise_rng = np.random.default_rng(homing_seed)
        self.backlash = np.radians(np.asarray(errors.backlash_deg, dtype=float))
        self.compliance = 1.0 / np.asarray(errors.stiffness_nm_per_rad, dtype=float)
        #: steps the joints lag behind the motor counts (lost steps), per joint
        self.lost = np.zeros(6, dtype=np.int64)
        #: +1 / -1: direction of each joint's last motion (decides the backlash side)
        self.direction = np.ones(6)
        #: joint zero errors from homing (steps), redrawn at every homing
        self.zero = np.zeros(6, dtype=np.int64)

    # ---------------------------------------------------------------- kinematic state

    def home(self, directions: ArrayLike) -> None:
        """After homing: backlash taken up towards the switch, new zero jitter."""
        d = np.asarray(directions, dtype=float)
        self.direction = np.where(d < 0, -1.0, 1.0)
        j = self.errors.homing_jitter_steps
        self.zero = self.noise_rng.integers(-j, j + 1, 6) if j else np.zeros(6, dtype=np.int64)
        self.lost[:] = 0

    def joint_angles(self, motor_steps: ArrayLike, directions: ArrayLike | None = None) -> F64:
        """``(K, 6)`` real joint angles (rad) for motor counts ``(K, 6)``.

        ``directions`` ``(K, 6)``: the direction of motion at each state (+-1; 0 keeps the
        previous). Backlash: the joint output lags the motor by half the play on the side it
        was last driven from.
        """
        s = np.atleast_2d(np.asarray(motor_steps, dtype=np.int64))
        q = K.steps_to_angles(self.nominal, s - self.lost - self.zero)
        if not np.any(self.backlash):
            return q
        if directions is None:
            dirs = np.broadcast_to(self.direction, s.shape)
        else:
            dirs = _held_directions(np.asarray(directions, dtype=float), self.direction)
        return q - 0.5 * self.backlash * dirs

    def path_directions(self, start: ArrayLike, motor_path: ArrayLike) -> F64:
        """Per-state motion directions along a path of motor counts (for :meth:`joint_angles`)."""
        p = np.atleast_2d(np.asarray(motor_path, dtype=np.int64))
        prev = np.vstack([np.asarray(start, dtype=np.int64)[None], p[:-1]])
        return np.sign(p - prev).astype(float)

    def commit_directions(self, dirs: ArrayLike) -> None:
        """Remember the last non-zero direction of every joint after a move."""
        d = _held_directions(np.atleast_2d(np.asarray(dirs, dtype=float)), self.direction)
        self.direction = d[-1].copy()

    def tool_poses(self, q: ArrayLike) -> F64:
        """``(K, 4, 4)`` true tool (ball centre) poses: the true DH chain, J2/J3's tilt and the
        sag of J2 and J3 under the arm's weight."""
        qa = np.atleast_2d(np.asarray(q, dtype=float))
        if not (self.beta2 or any(self.errors.gravity_masses_kg)):
            return K.fk(self.true_kin, qa)
        qa = qa + self.gravity_deflection(qa)
        a = K.link_transforms(self.true_kin, qa)
        t = a[:, 0]
        for i in range(1, 6):
            if i == 2 and self.beta2:
                t = t @ _rot_y(self.beta2)
            t = t @ a[:, i]
        return t @ self.true_kin.flange_T_tool

    def gravity_deflection(self, q: ArrayLike) -> F64:
        """``(K, 6)`` joint deflections (rad) under the arm's own weight: lumped masses at the
        middle of the forearm and at the wrist centre (``gravity_masses_kg``), their torque
        about the J2 and J3 axes over the joints' stiffness (``stiffness_nm_per_rad``)."""
        qa = np.atleast_2d(np.asarray(q, dtype=float))
        out = np.zeros_like(qa)
        m_fore, m_wrist = self.errors.gravity_masses_kg
        if not (m_fore or m_wrist):
            return out
        fr = K.fk_frames(self.true_kin, qa)  # base, frames 1..6, tool
        elbow, wrist = fr[:, 3, :3, 3], fr[:, 4, :3, 3]  # J3 / J4 origins: elbow, wrist centre
        weights = ((0.5 * (elbow + wrist), m_fore), (wrist, m_wrist))
        stiff = np.asarray(self.errors.stiffness_nm_per_rad, dtype=float)
        for j in (1, 2):  # J2, J3: axes z_1, z_2 through the origins of frames 1, 2
            z, o = fr[:, j, :3, 2], fr[:, j, :3, 3]
            tau = np.zeros(len(qa))
            for p, m in weights:
                force = np.array([0.0, 0.0, -m * G])
                tau += np.einsum("ij,ij->i", z, np.cross(p - o, force)) * 1e-3  # N*m
            out[:, j] = tau / stiff[j]
        return out

    # ---------------------------------------------------------------- the probe

    def pretravel_mm(self, direction_tool: ArrayLike) -> float:
        """Stylus deflection before the trigger for a contact pushing along ``direction_tool``
        (unit vector in the tool frame, z along the stylus, out of the probe)."""
        e = self.errors
        d = np.asarray(direction_tool, dtype=float)
        d = d / np.linalg.norm(d)
        lateral = math.hypot(d[0], d[1])
        phi = math.atan2(d[1], d[0])
        lat = e.pretravel_lateral_mm + e.lobing_mm * 0.5 * (1.0 - math.cos(3.0 * phi))
        return abs(d[2]) * e.pretravel_axial_mm + lateral * lat

    def compliance_mm(self, q: ArrayLike, direction_world: ArrayLike) -> float:
        """How far the tip yields back along the approach under the trigger force (mm)."""
        if self.errors.trigger_force_n == 0.0 or not np.any(np.isfinite(1.0 / self.compliance)):
            return 0.0
        j = K.jacobian(self.true_kin, np.atleast_2d(q))[0, :3, :]  # mm/rad
        n = np.asarray(direction_world, dtype=float)
        n = n / np.linalg.norm(n)
        tau = j.T @ (n * self.errors.trigger_force_n) * 1e-3  # N*mm -> N*m
        dq = self.compliance * tau  # rad
        return float(n @ (j @ dq))

    def trigger_radius(
        self, r_tip: float, q: ArrayLike, direction_world: ArrayLike, speed_mm_s: float = 0.0
    ) -> float:
        """The radius of the ball whose first contact is the trigger.

        The probe triggers once the commanded tip has moved past the first touch by the
        pre-travel plus the arm's yield under the trigger force (both along the approach), plus
        the distance covered during the trigger delay (``speed * trigger_delay_s``: the probe's
        switch and filter), plus noise; that is exactly the first contact of a ball smaller by
        that amount.
        """
        t = self.tool_poses(q)[0]
        d_tool = t[:3, :3].T @ np.asarray(direction_world, dtype=float)
        shrink = self.pretravel_mm(d_tool) + self.compliance_mm(q, direction_world)
        shrink += abs(speed_mm_s) * self.errors.trigger_delay_s
        if self.errors.trigger_noise_mm:
            shrink += float(self.noise_rng.normal(0.0, self.errors.trigger_noise_mm))
        return max(r_tip - shrink, 1e-6)

    def overshoot_lost_steps(
        self, q: ArrayLike, speed_mm_s: float, direction_world: ArrayLike
    ) -> I64:
        """Steps lost when the arm cannot stop within the probe's overtravel after a trigger.

        The arm keeps going ``v^2 / (2 a_brake)`` after the trigger; what exceeds the overtravel
        is pushed into the part and slips out of the joints (a persistent open-loop offset).
        Returns the lost steps per joint (also added to :attr:`lost`).
        """
        e = self.errors
        if not math.isfinite(e.brake_decel_mm_s2) or not math.isfinite(e.overtravel_mm):
            return np.zeros(6, dtype=np.int64)
        travel = speed_mm_s**2 / (2.0 * e.brake_decel_mm_s2)
        excess = travel - e.overtravel_mm
        if excess <= 0.0:
            return np.zeros(6, dtype=np.int64)
        j = K.jacobian(self.true_kin, np.atleast_2d(q))[0]
        n = np.asarray(direction_world, dtype=float)
        n = n / np.linalg.norm(n)
        twist = np.concatenate([n * excess, np.zeros(3)])
        dq = np.linalg.lstsq(j, twist, rcond=None)[0]
        lost = np.rint(dq * self.nominal.steps_per_rad).astype(np.int64)
        self.lost += lost
        return lost


def _held_directions(dirs: F64, initial: F64) -> F64:
    """Replace zeros (joint not moving) by the last non-zero direction before them."""
    out = np.array(dirs, dtype=float, copy=True)
    last = np.asarray(initial, dtype=float).copy()
    # vectorised forward fill per joint
    k = out.shape[0]
    idx = np.where(out != 0.0, np.arange(k)[:, None], -1)
    np.maximum.accumulate(idx, axis=0, out=idx)
    filled = np.where(idx >= 0, out[np.maximum(idx, 0), np.arange(out.shape[1])], last)
    return filled
