"""The simulated probe's stylus shaft and probe body against the world (docs/simulator.md).

The tip ball is :mod:`aracmm.sim.contact`'s. Behind it, in the tool frame (ball centre at the
origin, z out of the probe along the approach):

- the **stylus shaft**: the points within ``stylus_diameter_mm / 2`` of the segment from the
  ball centre back along ``-z`` for ``stylus_length_mm`` (a capsule; its part near the ball is
  inside the ball). A shaft touching something deflects the stylus: a trigger, as the ball's.
- the **probe body**: a solid cylinder with flat ends, ``body_diameter_mm`` across, from the
  stylus end up to the flange (``length_mm`` from the ball centre). It is rigid and has no
  switch: touching is a crash. The simulator is the truth, so the body is the cylinder itself
  here, not the capsule that contains it (:mod:`aracmm.inspection.collision`, conservative
  for planning: its rounded end stands out one radius below the body's flat end).

:meth:`ProbeShape.touching` says, for each of ``K`` tool poses (the step states of a run),
whether the shaft and the body touch a triangle or a plane of the world, exactly at each state
(the states are one motor step apart: a contact shallower than one step's motion of the body,
hundredths of a millimetre, can fall between two of them). Candidates are pruned with the
world's triangle blocks and boxes (exact).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from aracmm.inspection.collision import cylinder_hits as _cylinder_hits
from aracmm.inspection.collision import segment_triangle_distance

if TYPE_CHECKING:
    from aracmm.config import Probe
    from aracmm.sim.contact import ContactWorld

F64 = NDArray[np.float64]
B1 = NDArray[np.bool_]

#: States per batch of the per-state candidate search (bounds memory).
_STATES = 256


class ProbeShape:
    """The shaft and the body of ``probe`` against ``contact``'s triangles and planes."""

    def __init__(self, contact: ContactWorld, probe: Probe) -> None:
        self.contact = contact
        self.r_stylus = float(probe.stylus_diameter_mm) / 2.0
        self.l_stylus = float(probe.stylus_length_mm)
        self.r_body = float(probe.body_diameter_mm) / 2.0
        self.l_body = float(probe.length_mm) - self.l_stylus  # the cylinder's height

    def axes(self, poses: F64) -> tuple[F64, F64, F64, F64]:
        """Per ``(K, 4, 4)`` tool pose: the ball centre, the stylus end (= the body's lower
        face centre), the flange (the body's upper face centre) and the unit axis towards the
        flange (``-z`` of the tool), all ``(K, 3)``."""
        c = poses[:, :3, 3]
        up = -poses[:, :3, 2]
        s_end = c + self.l_stylus * up
        top = s_end + self.l_body * up
        return c, s_end, top, up

    def touching(self, poses: F64) -> tuple[B1, B1]:
        """``(stylus (K,), body (K,))``: whether each touches the world at each pose."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        c, s_end, top, up = self.axes(poses)
        k = len(poses)
        shaft = np.zeros(k, dtype=bool)
        body = np.zeros(k, dtype=bool)
        rs, rb = self.r_stylus, self.r_body
        for p, n in self.contact.planes:
            shaft |= np.minimum((c - p) @ n, (s_end - p) @ n) <= rs
            # the lowest point of a cylinder: an end face's centre less R times the sine
            sin = np.sqrt(np.clip(1.0 - (up @ n) ** 2, 0.0, 1.0))
            body |= np.minimum((s_end - p) @ n, (top - p) @ n) - rb * sin <= 0.0
        if len(self.contact.triangles) and k:
            self._triangles(c, s_end, rs, shaft, _capsule_hits)
            self._triangles(s_end, top, rb, body, _cylinder_hits)
        return shaft, body

    def _triangles(self, a: F64, b: F64, r: float, out: B1, exact: object) -> None:
        cw = self.contact
        lo_all = np.minimum(a, b) - r
        hi_all = np.maximum(a, b) + r
        cand = cw.candidates(lo_all.min(axis=0), hi_all.max(axis=0))
        if cand.size == 0:
            return
        tlo, thi = cw.lo[cand], cw.hi[cand]
        for s in range(0, len(a), _STATES):
            e = min(len(a), s + _STATES)
            todo = np.flatnonzero(~out[s:e]) + s
            if not todo.size:
                continue
            lo, hi = lo_all[todo], hi_all[todo]
            ov = np.all((thi[None] >= lo[:, None]) & (tlo[None] <= hi[:, None]), axis=2)
            ri, ci = np.nonzero(ov)
            if not ri.size:
                continue
            rows = todo[ri]
            hit = exact(a[rows], b[rows], r, cw.triangles[cand[ci]])  # type: ignore[operator]
            out[rows[hit]] = True


def _capsule_hits(a: F64, b: F64, r: float, tri: F64) -> B1:
    d, _, _ = segment_triangle_distance(a, b, tri)
    return np.asarray(d <= r)
