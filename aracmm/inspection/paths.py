"""How each inspection point is approached: the probe's orientation, the standoff, the way in
and out, all checked against the CAD mesh and the arm's reach before anything moves. Pure
math, the arm's base frame, mm.

A touch at the surface point ``p`` with unit outward normal ``n`` moves the ball centre along
``-n`` from the *start* ``p + (r + s) n`` (``s``: the standoff, shortened where the part leaves
less room, e.g. across a hole) to the search's *end* ``p - (travel - r) n``. The probe's axis
need not be along ``-n``: the ball is a sphere, so a wall can be touched sideways with the probe
pointing down. The axis is chosen in a cone about straight down (:func:`tool_axes`: the smallest
tilt that works, tilting towards the approach first). The way in: from the safe height (above
the part) straight down to an *entry* point and from there straight to the start; the entry is
above the start unless something is in the way (an overhang), then it is moved sideways
(:func:`entry_offsets`). The way out is the same in reverse.

Every place the probe passes is checked by a :class:`Clearance`: the ball keeps ``margin`` from
the mesh everywhere except where it is meant to touch, and (with the probe body's capsules, see
:mod:`aracmm.inspection.collision`) so do the stylus and the body. A line is checked at samples
``spacing`` apart; a distance is 1-Lipschitz along the line, so between two samples it cannot
dip by more than half the spacing, which the check adds to the margin.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.errors import AracmmError

F64 = NDArray[np.float64]

DOWN = np.array([0.0, 0.0, -1.0])
#: The tilts (deg from straight down) tried for the probe's axis, in order.
TILTS_DEG = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0)
#: How many azimuths are tried per tilt.
AZIMUTHS = 12
#: The shortest standoff (mm) a touch may be left with (the search must reach its speed).
MIN_STANDOFF_MM = 1.0


class PathError(AracmmError):
    """A point that cannot be touched: out of reach, or every way to it collides."""


@dataclass(frozen=True)
class Collision:
    """What a check found: the sample's index, the body part (ball, stylus, body, table) and
    its clearance there (mm; negative: inside)."""

    index: int
    part: str
    clearance: float


#: ``(tool poses (N, 4, 4), ball ball-margins (N,)) -> the first collision or None``. The ball's
#: required clearance is per pose (``ball_margin``: 0 where the ball may touch, as at the end of
#: a search); the stylus and body always keep the checker's own margin.
Clearance = Callable[[F64, F64], Collision | None]


@dataclass(frozen=True)
class TouchPath:
    """A planned touch (base frame): the tool ``rotation`` ``(3, 3)`` held throughout, the
    ball centre's ``above`` (safe height), ``entry``, ``start``, nominal ``contact`` and
    search ``end``, the standoff used (mm) and the probe's tilt from straight down (deg)."""

    name: str
    rotation: F64
    above: F64
    entry: F64
    start: F64
    contact: F64
    end: F64
    standoff: float
    tilt_deg: float

    @property
    def approach(self) -> F64:
        d = self.end - self.start
        return d / np.linalg.norm(d)

    def waypoints(self) -> F64:
        return np.array([self.above, self.entry, self.start, self.contact, self.end])


def tool_axes(approach: F64) -> list[tuple[float, F64]]:
    """Candidate probe axes ``(tilt_deg, axis)``: straight down first, then cones of growing
    tilt (at most horizontal: the stylus and body stay above the ball, so at the safe height
    they are above the part too); within a cone, the azimuths nearest the approach's first."""
    out: list[tuple[float, F64]] = [(0.0, DOWN.copy())]
    h = np.array([approach[0], approach[1], 0.0])
    phi0 = math.atan2(h[1], h[0]) if np.linalg.norm(h) > 1e-9 else 0.0
    order = sorted(range(AZIMUTHS), key=lambda k: min(k, AZIMUTHS - k))
    for tilt in TILTS_DEG[1:]:
        t = math.radians(tilt)
        for k in order:
            phi = phi0 + 2.0 * math.pi * k / AZIMUTHS
            out.append((tilt, np.array([math.sin(t) * math.cos(phi), math.sin(t) * math.sin(phi),
                                        -math.cos(t)])))  # fmt: skip
    return out


def entry_offsets(normal: F64) -> list[F64]:
    """Sideways moves of the entry point from above the start (mm, horizontal): none first,
    then along the normal's horizontal part (out from under an overhang), then every 45 deg,
    at 5 to 40 mm."""
    dirs = []
    h = np.array([normal[0], normal[1], 0.0])
    if np.linalg.norm(h) > 1e-6:
        dirs.append(h / np.linalg.norm(h))
    for k in range(8):
        a = 2.0 * math.pi * k / 8
        dirs.append(np.array([math.cos(a), math.sin(a), 0.0]))
    out = [np.zeros(3)]
    for s in (5.0, 10.0, 20.0, 30.0, 40.0):
        out.extend(s * d for d in dirs)
    return out


def sample_line(a: F64, b: F64, spacing: float) -> F64:
    """Points from ``a`` to ``b`` (both included) at most ``spacing`` apart, ``(k, 3)``."""
    n = max(1, math.ceil(float(np.linalg.norm(b - a)) / spacing))
    s = np.linspace(0.0, 1.0, n + 1)[:, None]
    return np.asarray(a + s * (b - a), dtype=float)


def free_standoff(distance: Callable[[F64], F64], contact: F64, normal: F64, r: float,
                  standoff: float, margin: float, spacing: float) -> float:  # fmt: skip
    """The longest standoff up to ``standoff`` along which the ball, backing out from the
    contact, stays clear of every other surface: at ``s`` mm out its distance from the mesh
    must be at least ``r + min(s, margin)`` (less half a sample spacing). ``distance``: the
    mesh's distance of points ``(k, 3) -> (k,)``."""
    s = np.arange(spacing, standoff + 0.5 * spacing, spacing)
    s = np.minimum(s, standoff)
    d = distance(contact[None] + s[:, None] * normal)
    need = r + np.minimum(s, margin) - 0.5 * spacing
    bad = np.flatnonzero(d < need)
    if bad.size == 0:
        return standoff
    return float(s[bad[0] - 1]) if bad[0] > 0 else 0.0


def poses_at(points: F64, rotation: F64) -> F64:
    """Tool poses ``(N, 4, 4)`` at ball centres ``(N, 3)``, all at ``rotation``."""
    return tf.oriented_poses(points, rotation)


@dataclass(frozen=True)
class PathSettings:
    """The tip radius, standoff, search past the surface, the safe height (base z of the
    ball centre above the part), the sample spacing and the ball's margin (mm)."""

    tip_radius: float
    standoff: float
    max_travel: float
    safe_z: float
    spacing: float = 0.5
    margin: float = 1.0


def plan_touch(
    name: str,
    point: F64,
    normal: F64,
    settings: PathSettings,
    kin: K.Kinematics,
    clearance: Clearance,
    distance: Callable[[F64], F64],
    near: F64 | None = None,
) -> TouchPath:
    """The first orientation and entry (in :func:`tool_axes` and :func:`entry_offsets`
    order) whose waypoints the arm reaches and whose whole way in, search and way out are
    clear; else :class:`PathError` naming the point and what was in the way."""
    s = settings
    r = s.tip_radius
    n = normal / np.linalg.norm(normal)
    contact = point + r * n
    standoff = free_standoff(distance, contact, n, r, s.standoff, s.margin, s.spacing / 2)
    if standoff < MIN_STANDOFF_MM:
        raise PathError(
            f"point {name!r}: no room to approach: the ball would touch another surface"
            f" within {MIN_STANDOFF_MM:g} mm of the point"
        )
    start = contact + standoff * n
    end = point - (s.max_travel - r) * n
    if start[2] > s.safe_z:
        raise PathError(f"point {name!r}: its start is above the safe height {s.safe_z:.1f} mm")
    approach = -n
    search = sample_line(start, contact, s.spacing)
    along = np.linalg.norm(search - contact, axis=1)
    search_margin = np.minimum(along, s.margin) - 0.5 * s.spacing
    worst: Collision | None = None
    worst_tilt = 0.0
    unreachable = 0
    for tilt, axis in tool_axes(approach):
        rot = tf.approach_poses(start[None], axis[None])[0, :3, :3]
        # the search is checked first: it does not depend on the entry
        c = clearance(poses_at(search, rot), search_margin)
        if c is not None:
            if worst is None:  # the first, at the least tilt, is the one to name
                worst, worst_tilt = c, tilt
            continue
        if not K.ik(kin, poses_at(np.array([start, contact, end]), rot), near=near).ok.all():
            unreachable += 1
            continue
        for off in entry_offsets(n):
            entry = start + off
            above = np.array([entry[0], entry[1], s.safe_z])
            if not K.ik(kin, poses_at(np.array([above, entry]), rot), near=near).ok.all():
                unreachable += 1
                continue
            way = np.vstack(
                [sample_line(above, entry, s.spacing), sample_line(entry, start, s.spacing)]
            )
            c = clearance(poses_at(way, rot), np.full(len(way), s.margin - 0.5 * s.spacing))
            if c is not None:
                if worst is None:
                    worst, worst_tilt = c, tilt
                continue
            return TouchPath(name, rot, above, entry, start, contact, end, standoff, tilt)
    if worst is None:
        raise PathError(
            f"point {name!r}: out of the arm's reach with every probe tilt up to 90 deg"
        )
    raise PathError(
        f"point {name!r}: every way to it collides (e.g. the {worst.part} at tilt"
        f" {worst_tilt:g} deg, {worst.clearance:.2f} mm clear; {unreachable} ways out of reach)"
    )


def check_transit(poses: F64, clearance: Clearance, margin: float) -> Collision | None:
    """A transition's sampled tool poses (e.g. a joint move's, by forward kinematics) against
    the part, every body part with ``margin``."""
    return clearance(poses, np.full(len(poses), margin))


def joint_path_poses(kin: K.Kinematics, q0: F64, q1: F64, samples: int) -> F64:
    """Tool poses ``(samples, 4, 4)`` along the joint-interpolated move from ``q0`` to ``q1``
    (every joint follows one time law, so the path is the straight line in joint space)."""
    s = np.linspace(0.0, 1.0, samples)[:, None]
    return np.asarray(K.fk(kin, q0 + s * (q1 - q0)), dtype=float)


def ball_clearance(
    distance: Callable[[F64], F64], r: float, floor_z: float | None = None
) -> Clearance:
    """A :data:`Clearance` for the ball alone: its distance from the mesh at least ``r`` plus
    the pose's margin, and (``floor_z``) its lowest point above that height by the margin."""

    def check(poses: F64, margins: F64) -> Collision | None:
        c = poses[:, :3, 3]
        clear = distance(c) - r
        bad = np.flatnonzero(clear < margins)
        if floor_z is not None:
            low = c[:, 2] - r - floor_z
            bad_floor = np.flatnonzero(low < np.maximum(margins, 0.0))
            if bad_floor.size and (bad.size == 0 or bad_floor[0] < bad[0]):
                i = int(bad_floor[0])
                return Collision(i, "table", float(low[i]))
        if bad.size:
            i = int(bad[0])
            return Collision(i, "ball", float(clear[i]))
        return None

    return check


def combine(checks: Sequence[Clearance]) -> Clearance:
    """The first collision (lowest sample index) any of ``checks`` finds."""

    def check(poses: F64, margins: F64) -> Collision | None:
        found = [c for c in (f(poses, margins) for f in checks) if c is not None]
        return min(found, key=lambda c: c.index) if found else None

    return check
