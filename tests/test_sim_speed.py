"""The faster paths of issue 20 part 3 against the code they replaced, kept here as references:
each must give the same answer, bit for bit, on seeded random cases (and the edge cases that
choose between branches).

- :meth:`ContactWorld.touches` and :meth:`ContactWorld.touches_many` against
  ``first_contact(centre[None], r) is not None`` (what the board's probe input asked before);
- ``execution._touching`` (vectorised over centre x candidate pairs) against the loop it
  replaced;
- ``ContactWorld._triangles_first`` (pairs farther than r from a triangle's plane left out
  before the sweep) against the sweep of every pair whose boxes meet;
- ``execution._step_states`` (every queued segment's Bresenham states at once) against
  :func:`bresenham_offsets` segment by segment;
- :func:`validate_segments` (a frame's checks at once) against the segment-by-segment loop;
- the :class:`Decoder`'s piece-wise path for chunks without STOP and ESC bytes against its
  byte-by-byte path (frames, counters and the state carried to the next chunk).

The scans' outputs as a whole are tests/test_speed_identity.py's.
"""

from __future__ import annotations

import numpy as np
import pytest

from aracmm.geometry import closest_points
from aracmm.link import protocol as P
from aracmm.link.protocol import Code
from aracmm.link.protocol.segments import SEG_RESERVED
from aracmm.link.protocol.wire import Decoder
from aracmm.sim.contact import ContactWorld, _sweep_sphere_triangles
from aracmm.sim.execution import _step_states, _touching
from aracmm.sim.port import world_path
from aracmm.sim.world import load_world

# ---------------------------------------------------------------------------- references


def touching_reference(contact: ContactWorld, centers: np.ndarray, r: float) -> np.ndarray:
    """``execution._touching`` as it was: centre by centre."""
    out = np.zeros(len(centers), dtype=bool)
    for p, n in contact.planes:
        out |= (centers - p) @ n <= r
    if len(contact.triangles) and len(centers):
        cand = contact.candidates(centers.min(axis=0) - r, centers.max(axis=0) + r)
        if cand.size:
            tri = contact.triangles[cand]
            for i in np.nonzero(~out)[0]:
                q = closest_points(np.broadcast_to(centers[i], (len(tri), 3)), tri)
                out[i] = bool(np.min(np.sum((q - centers[i]) ** 2, axis=1)) <= r * r)
    return out


def validate_reference(records, planned, max_steps, max_rate, active_limits=0, to_max=(False,) * 6):
    """``validate_segments`` as it was: segment by segment."""
    pos = np.asarray(planned, dtype=np.int64).copy()
    mx = np.asarray(max_steps, dtype=np.int64)
    rate = np.asarray(max_rate, dtype=np.int64)
    active = np.array([(active_limits >> j) & 1 for j in range(6)], dtype=bool)
    to_max = np.asarray(to_max, dtype=bool)
    for k, rec in enumerate(records):
        dur = int(rec["duration_us"])
        if int(rec["flags"]) & SEG_RESERVED or dur == 0:
            return Code.BAD_ARGUMENT, (k << 4) | 0x0F, pos
        d = rec["steps"].astype(np.int64)
        fast = np.abs(d) * 1_000_000 > rate * dur
        if fast.any():
            return Code.TOO_FAST, (k << 4) | int(np.argmax(fast)), pos
        end = pos + d
        out = (end < 0) | (end > mx)
        if out.any():
            return Code.SOFT_LIMIT, (k << 4) | int(np.argmax(out)), pos
        toward = active & (d != 0) & ((d > 0) == to_max)
        if toward.any():
            return Code.LIMIT_ACTIVE, (k << 4) | int(np.argmax(toward)), pos
        pos = end
    return Code.OK, 0, pos


def triangles_first_reference(
    contact: ContactWorld, c: np.ndarray, r: float
) -> tuple[int, float, int] | None:
    """``ContactWorld._triangles_first`` as it was: every (piece, triangle) pair whose boxes
    meet is swept, without the plane-distance filter."""
    cand = contact.candidates(c.min(axis=0) - r, c.max(axis=0) + r)
    if cand.size == 0:
        return None
    lo_t, hi_t = contact.lo[cand], contact.hi[cand]
    for s in range(0, len(c) - 1, 256):
        e = min(len(c) - 1, s + 256)
        a, b = c[s:e], c[s + 1 : e + 1]
        plo, phi = np.minimum(a, b) - r, np.maximum(a, b) + r
        overlap = np.all((hi_t[None] >= plo[:, None]) & (lo_t[None] <= phi[:, None]), axis=2)
        pi, ti = np.nonzero(overlap)
        if pi.size == 0:
            continue
        tri = contact.triangles[cand[ti]]
        t = _sweep_sphere_triangles(a[pi], b[pi] - a[pi], r, tri, contact.normals[cand[ti]])
        ok = np.isfinite(t)
        if ok.any():
            j = int(np.argmin(np.where(ok, pi + t, np.inf)))
            return s + int(pi[j]), float(t[j]), int(cand[ti[j]])
    return None


class ByteDecoder(Decoder):
    """The decoder with its byte-by-byte path only (as it was)."""

    def feed(self, data):  # type: ignore[no-untyped-def]
        data = bytes(data)
        self.stats.bytes_in += len(data)
        return self._feed_bytes(data, [])


# ---------------------------------------------------------------------------- contact


@pytest.fixture(scope="module")
def wing() -> ContactWorld:
    return load_world(world_path("wing")).contact


def _centres_near(contact: ContactWorld, rng: np.random.Generator, n: int, r: float) -> np.ndarray:
    """Centres on, just off and just inside the surface (the cases that decide touching)."""
    tri = contact.triangles[rng.integers(0, len(contact.triangles), n)]
    w = rng.dirichlet(np.ones(3), n)
    on = np.einsum("ni,nij->nj", w, tri)
    normal = contact.normals[rng.integers(0, len(contact.normals), n)]
    off = rng.choice([-1.0, 1.0], n)[:, None] * rng.uniform(0.9, 1.1, (n, 1)) * r
    return on + off * normal + rng.normal(0.0, 0.05, (n, 3))


def test_touches_is_the_one_point_sweep(wing: ContactWorld) -> None:
    rng = np.random.default_rng(20)
    r = 1.0
    centres = np.vstack([_centres_near(wing, rng, 300, r), [[300.0, 0.0, 0.5], [300, 0, 1.5]]])
    with np.errstate(invalid="ignore"):
        ref = np.array([wing.first_contact(c[None], r) is not None for c in centres])
        one = np.array([wing.touches(c, r) for c in centres])
        many = wing.touches_many(centres, r)
    assert 40 < ref.sum() < 260  # both answers are well represented
    assert np.array_equal(one, ref)
    assert np.array_equal(many, ref)
    assert wing.touches_many(np.zeros((0, 3)), r).shape == (0,)


def test_first_contact_plane_filter_keeps_every_first_touch(wing: ContactWorld) -> None:
    """Probing paths (straight, stepped, towards the surface from 0-3 mm off, some ending
    inside it, some grazing it) and wandering ones: the same first touch, bit for bit."""
    rng = np.random.default_rng(23)
    hits = 0
    for k in range(150):
        target = _centres_near(wing, rng, 1, 0.0)[0]
        d = rng.normal(0.0, 1.0, 3)
        d /= np.linalg.norm(d)
        start = target + d * rng.uniform(0.0, 3.0)
        end = target - d * rng.uniform(-2.5, 1.5)
        n = int(rng.integers(2, 600))
        path = start + np.linspace(0.0, 1.0, n)[:, None] * (end - start)
        if k % 3 == 0:
            path = path + np.cumsum(rng.normal(0.0, 0.01, path.shape), axis=0)
        for r in (0.5, 1.0):
            with np.errstate(invalid="ignore"):
                got = wing._triangles_first(path, r)
                ref = triangles_first_reference(wing, path, r)
            assert got == ref
            hits += got is not None
    assert 50 < hits < 280


def test_touches_on_a_world_without_triangles() -> None:
    table = ContactWorld(np.zeros((0, 3, 3)), [((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))])
    c = np.array([[0.0, 0.0, 0.9], [0.0, 0.0, 1.0], [0.0, 0.0, 1.1]])
    assert [table.touches(x, 1.0) for x in c] == [True, True, False]
    assert table.touches_many(c, 1.0).tolist() == [True, True, False]


def test_touching_vectorised_is_the_loop(wing: ContactWorld) -> None:
    rng = np.random.default_rng(21)
    for _ in range(20):
        base = _centres_near(wing, rng, 1, 1.0)[0]
        centres = base + np.cumsum(rng.normal(0.0, 0.3, (16, 3)), axis=0)
        for r in (0.5, 1.0, 2.0):
            assert np.array_equal(_touching(wing, centres, r), touching_reference(wing, centres, r))


# ---------------------------------------------------------------------------- segments


def test_validate_segments_at_once_is_the_loop() -> None:
    rng = np.random.default_rng(22)
    mx = np.array([15000, 7000, 9000, 12000, 5000, 8000])
    rate = np.array([4000, 3000, 3000, 5000, 5000, 5000])
    codes = set()
    for trial in range(600):
        n = int(rng.integers(0, 9))
        steps = rng.integers(-120, 121, (n, 6))
        dur = rng.integers(0 if trial % 7 == 0 else 1, 60_000, n)
        flags = rng.choice([0, 1, 2, 3, 4], n, p=[0.4, 0.3, 0.2, 0.05, 0.05])
        rec = np.zeros(n, P.SEGMENT_DTYPE)
        rec["steps"], rec["duration_us"], rec["flags"] = steps, dur, flags
        start = rng.integers(-50, 200, 6) if trial % 3 else mx - rng.integers(0, 200, 6)
        active = int(rng.integers(0, 64)) if trial % 2 else 0
        to_max = rng.integers(0, 2, 6).astype(bool)
        got = P.validate_segments(rec, start, mx, rate, active, to_max)
        ref = validate_reference(rec, start, mx, rate, active, to_max)
        assert got[:2] == ref[:2]
        assert np.array_equal(got[2], ref[2])
        codes.add(got[0])
    assert codes == {
        Code.OK, Code.BAD_ARGUMENT, Code.TOO_FAST, Code.SOFT_LIMIT, Code.LIMIT_ACTIVE
    }  # fmt: skip


# ---------------------------------------------------------------------------- decoder


def _stream(rng: np.random.Generator) -> bytes:
    """Frames, some damaged (bytes cut, flipped, LEN too big), with junk and STOPs between."""
    out = bytearray()
    for i in range(60):
        msg = P.Progress(P.Status(done=int(rng.integers(0, 65536)), rx_count=i * 37))
        wire = bytearray(P.encode(msg, i & 0xFF))
        kind = rng.integers(0, 6)
        if kind == 1 and len(wire) > 4:
            del wire[int(rng.integers(1, len(wire) - 1))]
        elif kind == 2:
            wire[int(rng.integers(1, len(wire) - 1))] ^= 1 << int(rng.integers(0, 8))
        elif kind == 3:
            wire[1] = 0xF0  # LEN beyond the limit
        out += wire
        if rng.random() < 0.2:
            out += bytes(rng.integers(0, 256, int(rng.integers(1, 6))).astype(np.uint8))
    return bytes(out)


@pytest.mark.parametrize("seed", range(8))
def test_decoder_piecewise_is_bytewise(seed: int) -> None:
    rng = np.random.default_rng(seed)
    data = _stream(rng)
    cuts = np.sort(rng.integers(0, len(data), 25))
    chunks = [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]
    fast, slow = Decoder(max_payload=64), ByteDecoder(max_payload=64)
    plain = 0
    for c in chunks:
        plain += b"\x18" not in c and b"\x7d" not in c
        got, ref = fast.feed(c), slow.feed(c)
        assert [repr(x) for x in got] == [repr(x) for x in ref]
        assert fast.stats == slow.stats
        assert (fast._open, fast._raw, fast._esc, fast._bad) == (
            slow._open, slow._raw, slow._esc, slow._bad
        )  # fmt: skip
    assert plain > 5 and fast.stats.frames > 10


def test_step_states_at_once_are_bresenham_segment_by_segment() -> None:
    rng = np.random.default_rng(24)
    for _ in range(200):
        n_seg = int(rng.integers(1, 12))
        deltas = rng.integers(-40, 41, (n_seg, 6)) * (rng.random((n_seg, 1)) < 0.85)
        start = rng.integers(0, 10_000, 6)
        ticks = np.abs(deltas).max(axis=1)
        blocks, pos = [], start
        for d, n in zip(deltas, ticks, strict=True):
            if n:
                st = pos + P.bresenham_offsets(d, np.arange(1, n + 1))
                blocks.append(st)
                pos = st[-1]
        ref = np.concatenate(blocks) if blocks else np.zeros((0, 6), np.int64)
        got = _step_states(start, deltas, ticks)
        assert got.dtype == np.int64
        assert np.array_equal(got, ref)
