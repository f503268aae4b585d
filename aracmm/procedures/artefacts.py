"""Touching reference spheres, for the sphere, point and volumetric tests and qualification.

Where to touch and how to get there is planned in :mod:`aracmm.metrology` (patterns,
waypoints, the point high over a sphere); here the machine does it: :func:`run_sphere_pattern`
touches a pattern (each touch one :mod:`~aracmm.procedures.cycle` along the normal),
:func:`locate_sphere` fits the centre, :func:`find_sphere` finds a sphere that is not quite
where it was said to be, and :func:`travel_over` is the rise, turn and travel between them.
Lengths in mm, speeds in mm/s.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.errors import AracmmError
from aracmm.fitting import fit_sphere
from aracmm.machine import TRAVEL_SPEED_MM_S, Machine
from aracmm.metrology import (
    ProbePoint,
    find_range,
    plan_sphere_waypoints,
    sphere_pattern,
    travel_top,
)
from aracmm.planning import ProbeCycle
from aracmm.procedures.cycle import touch

F64 = NDArray[np.float64]

#: The searching speed (mm/s) of :func:`find_sphere`'s single touches.
FIND_SPEED_MM_S = 30.0
#: The measuring touch speed (mm/s) of the sphere tests and qualification by default.
TOUCH_SPEED_MM_S = 5.0


def rise_to(machine: Machine, z_mm: float, *, only_up: bool = False, tol_mm: float = 0.0) -> None:
    """Straight up (or down) to height ``z_mm`` where the ball is; with ``only_up`` only when
    it is lower than ``z_mm - tol_mm``."""
    here = machine.position()
    if only_up and not here[2] < z_mm - tol_mm:
        return
    machine.move(np.array([here[0], here[1], z_mm]), TRAVEL_SPEED_MM_S)


def travel_over(
    machine: Machine,
    target: F64,
    *,
    rotation: ArrayLike | None = None,
    branch: int | None = None,
    rise: bool = True,
    only_up: bool = False,
    tol_mm: float = 0.0,
    speed: float = TRAVEL_SPEED_MM_S,
) -> None:
    """Rise to ``target``'s height (:func:`rise_to`, unless not ``rise``), turn the tool to
    ``rotation`` (with IK ``branch``) if given, and travel (a joint move) to ``target``."""
    if rise:
        here = machine.position()
        if not only_up or here[2] < target[2] - tol_mm:
            machine.move(np.array([here[0], here[1], target[2]]), speed)
    if rotation is not None:
        machine.set_orientation(rotation, branch)
    machine.travel(target, speed)


def sphere_missed(
    exc: Exception, where: str = "--center", find: bool = False, diameter: float = 0.0
) -> AracmmError:
    """A search that found nothing: most likely the sphere is not where it was said to be
    (``find``: not even within :func:`~aracmm.metrology.find_range` of it)."""
    if find:
        return AracmmError(
            f"{exc}: the sphere is not where {where} says, even searching"
            f" {find_range(diameter):g} mm past its nominal surface (--find); give its centre"
            " more closely"
        )
    return AracmmError(
        f"{exc}: the sphere is not where {where} says (the searches reach 3 mm past its"
        " nominal surface); give its centre more closely, or add --find"
    )


def run_sphere_pattern(
    machine: Machine,
    points: list[ProbePoint],
    center: ArrayLike,
    diameter: float,
    tip_radius: float,
    *,
    fast_speed: float = 30.0,
    touch_speed: float = TOUCH_SPEED_MM_S,
    backoff: float = 0.5,
    travel_speed: float = TRAVEL_SPEED_MM_S,
    double: bool = True,
    clearance: float = 5.0,
    vernier: bool = False,
) -> F64:
    """Touch every point of a pattern (double touch along the normal, or a single one at
    ``fast_speed``); the ball centres ``(n, 3)``. ``machine``: the probe pointing down;
    ``clearance``: of the travel around the sphere (:func:`plan_sphere_waypoints`);
    ``vernier``: each measuring touch located finer than a joint step
    (:func:`aracmm.procedures.cycle.refine`). Probe errors propagate."""
    if double:
        cycle = ProbeCycle(
            fast_speed=fast_speed, touch_speed=touch_speed, backoff=backoff, vernier=vernier
        )
    else:
        cycle = ProbeCycle(double_touch=False, touch_speed=fast_speed, backoff=backoff)
    centres = []
    ways = plan_sphere_waypoints(points, center, diameter, tip_radius, clearance)
    for p, (above, outside, start) in zip(points, ways, strict=True):
        travel_over(machine, above, only_up=True, tol_mm=1e-9, speed=travel_speed)
        if above[2] - outside[2] > 1e-9:
            machine.move(outside, travel_speed)
        if float(np.linalg.norm(start - outside)) > 1e-9:
            machine.move(start, travel_speed)
        c = touch(machine, p.end, p.approach, cycle)
        centres.append(c)
        machine.move(c + (np.linalg.norm(start - c)) * p.normal, travel_speed)
    return np.array(centres)


def find_sphere(
    machine: Machine,
    center: ArrayLike,
    diameter: float,
    tip_radius: float,
    *,
    speed: float = FIND_SPEED_MM_S,
) -> F64:
    """A rough centre of a sphere up to :func:`~aracmm.metrology.find_range` from ``center``
    in any direction: the 5-point pattern with searches that long (single touches at
    ``speed``), fitted. The measuring pattern then goes around it."""
    rng = find_range(diameter)
    pts = sphere_pattern(center, diameter, tip_radius, "5", standoff=rng, overtravel=rng)
    balls = run_sphere_pattern(machine, pts, center, diameter, tip_radius, fast_speed=speed,
                               double=False, clearance=5.0 + rng)  # fmt: skip
    return fit_sphere(balls).center


def locate_sphere(
    machine: Machine,
    center: ArrayLike,
    diameter: float,
    tip_radius: float,
    *,
    pattern: str = "5",
    touch_speed: float = TOUCH_SPEED_MM_S,
    find: bool = False,
    vernier: bool = False,
) -> tuple[F64, F64]:
    """Touch ``pattern`` on a sphere with the machine's current orientation and fit it:
    ``(fitted centre, ball centres (n, 3))``; ``find``: around the centre
    :func:`find_sphere` finds first; ``vernier``: vernier measuring touches. The arm is left
    high over the sphere."""
    if find:
        center = find_sphere(machine, center, diameter, tip_radius)
    pts = sphere_pattern(center, diameter, tip_radius, pattern)
    balls = run_sphere_pattern(
        machine, pts, center, diameter, tip_radius, touch_speed=touch_speed, vernier=vernier
    )
    rise_to(machine, float(travel_top(center, diameter, tip_radius)[2]))
    return fit_sphere(balls).center, balls
