"""The machined test part of issue 19 (docs/inspection.md, "The test part"): its CAD mesh
against the nominal drawing, the inspection plan's points on the mesh with the mesh's normals,
the clearances of the ball and stylus, the reach of every touch, the worlds ``part`` and
``part_obstacle``, and the 3-2-1 alignment on the simulator.

The references are independent of the mesh's construction: the volume from the drawing's
figures, trimesh's ray casts and closest points (a second implementation of the mesh queries),
the analytic faceting of a 128-gon, and the world's own placement of the part."""

from __future__ import annotations

import fnmatch
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from aracmm import transforms as tf
from aracmm.cli import main_group
from aracmm.compare import datum as D
from aracmm.config import load_model
from aracmm.machine import check_reachable
from aracmm.procedures import align as A
from aracmm.sim.port import world_path
from aracmm.sim.world import load_world

ROOT = Path(__file__).resolve().parent.parent
NOMINAL = tomllib.loads((ROOT / "examples/inspect/part_nominal.toml").read_text())
PLAN_FILE = ROOT / "examples" / "inspect" / "part.toml"
PLAN = tomllib.loads(PLAN_FILE.read_text())
ALIGN_PLAN = ROOT / "examples" / "inspect" / "part_321.toml"
STL = ROOT / "configs" / "sim" / "meshes" / "inspection_part.stl"
MESH = trimesh.load(STL, force="mesh")
#: The placement configs/sim/part.toml states (and the plans' comments use).
BASE_T_PART = tf.pose(np.array([275.0, -45.0, 0.0]), np.radians([0.0, 0.0, 12.0]))[0]
#: The part's bounding box corners (part frame, with the overhang and the boss).
CORNERS = np.array([[x, y, z] for x in (0, 100) for y in (0, 70) for z in (0, 40)], float)
TIP_R = 2.0  # the ball (Ø4)
STYLUS_R = 1.0  # the stylus (Ø2)
STYLUS_LEN = 30.0
STANDOFF = 5.0  # the touch starts this far before the ball centre at contact
BODY_CLEARANCE = 5.0  # where the stylus meets the probe's body, clear of the part by this
SEGMENTS = int(NOMINAL["mesh"]["segments"])
#: Binary STL stores float32: a vertex is off its float64 position by half an ulp, at most
#: 2**-18 * 64 mm = 3.8e-6 mm per coordinate in this part's range (< 128 mm).
F32 = 4e-6
SLANT = math.radians(NOMINAL["slant"]["angle_deg"])
SLANT_N = np.array([math.sin(SLANT), 0.0, math.cos(SLANT)])
#: The outward normal and offset (n . p = d) of each plane feature, from the drawing.
PLANES = {
    "top": (np.array([0.0, 0.0, 1.0]), NOMINAL["block"]["size_mm"][2]),
    "ledge": (np.array([0.0, 0.0, 1.0]), NOMINAL["ledge"]["top_z_mm"]),
    "pocket-floor": (np.array([0.0, 0.0, 1.0]), NOMINAL["pocket"]["min_mm"][2]),
    "slant": (SLANT_N, float(SLANT_N @ NOMINAL["slant"]["edge"])),
}


def _features(kind: str) -> list[dict[str, Any]]:
    return [f for f in PLAN["feature"] if f["type"] in kind.split("|")]


def _ring(f: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The touches of a circle or cylinder feature as the plan format defines them: ``count``
    per depth from ``start_deg`` about the axis (from part +x), on the nominal diameter; the
    outward normal of the surface (towards the axis in a hole)."""
    c, axis = np.array(f["center"], float), np.array(f["axis"], float)
    e1 = np.array([1.0, 0.0, 0.0]) - axis[0] * axis
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    pts, nrm = [], []
    for depth in f["depths_mm"]:
        for k in range(f["count"]):
            a = math.radians(f["start_deg"] + 360.0 * k / f["count"])
            u = math.cos(a) * e1 + math.sin(a) * e2
            pts.append(c - depth * axis + f["diameter_mm"] / 2.0 * u)
            nrm.append(-u if f["kind"] == "hole" else u)
    return np.array(pts), np.array(nrm)


def _touches() -> list[tuple[str, np.ndarray, np.ndarray, float]]:
    """Every touch of the plan: (name, surface point, outward normal, how far it may be off
    the mesh): the single points and plane points exactly, the rings' points on the nominal
    cylinder, which lie on the faceted wall's edges up to float32 (the 128-gon's vertices)."""
    out = []
    for p in PLAN["point"]:
        out.append((p["name"], np.array(p["at"], float), np.array(p["normal"], float), 1e-6))
    for f in _features("plane"):
        n = PLANES[f["name"]][0]
        out += [(f["name"], np.array(p, float), n, 1e-6) for p in f["points"]]
    for f in _features("circle|cylinder"):
        pts, nrm = _ring(f)
        out += [(f["name"], p, n, F32) for p, n in zip(pts, nrm, strict=True)]
    return out


TOUCHES = _touches()
UNDERSIDE = {p["name"] for p in PLAN["point"] if p["normal"] == [0.0, 0.0, -1.0]}


def _distance(points: np.ndarray) -> np.ndarray:
    return np.asarray(trimesh.proximity.closest_point(MESH, np.atleast_2d(points))[1])


# ------------------------------------------------------------------------------ the mesh


def test_mesh_is_a_closed_outward_solid_with_the_drawings_volume() -> None:
    """Watertight, consistently wound outward (a positive volume), and the volume the drawing
    gives: block - ledge - slant wedge + overhang - hole + boss - pocket, the hole and boss as
    the 128-gons they are (area n/2 r^2 sin(2 pi / n))."""
    assert MESH.is_watertight and MESH.is_winding_consistent and MESH.is_volume
    sx, sy, sz = NOMINAL["block"]["size_mm"]
    ledge = NOMINAL["ledge"]
    drop = sz - NOMINAL["slant"]["edge"][2]  # the slant's height
    wedge = 0.5 * drop * (drop / math.tan(SLANT)) * (sy - ledge["width_mm"])
    lip = np.subtract(NOMINAL["overhang"]["max_mm"], NOMINAL["overhang"]["min_mm"]).prod()
    pocket = np.subtract(NOMINAL["pocket"]["max_mm"], NOMINAL["pocket"]["min_mm"]).prod()

    def gon(d: float) -> float:
        return SEGMENTS / 2.0 * (d / 2.0) ** 2 * math.sin(2 * math.pi / SEGMENTS)

    boss = NOMINAL["boss"]
    volume = (
        sx * sy * sz
        - sx * ledge["width_mm"] * (sz - ledge["top_z_mm"])
        - wedge
        + lip
        - gon(NOMINAL["hole"]["diameter_mm"]) * sz
        + gon(boss["diameter_mm"]) * boss["height_mm"]
        - pocket
    )
    assert MESH.volume == pytest.approx(volume, rel=1e-8)  # float32 vertices: ~1e-9 relative
    assert np.allclose(MESH.bounds, [[0, 0, 0], [100, 70, 40]], atol=F32)
    # outward: a ray from above the top hits a face whose normal points up (at the ray)
    loc, _, tri = MESH.ray.intersects_location(
        [[70.0, 30.0, 50.0]], [[0.0, 0.0, -1.0]], multiple_hits=False
    )
    assert np.allclose(loc, [[70.0, 30.0, 30.0]]) and MESH.face_normals[tri[0]][2] > 0.999999


@pytest.mark.parametrize("name", ["hole", "boss"])
def test_cylinders_faceting_below_0005_mm(name: str) -> None:
    """The wall's vertices lie on the nominal circle (float32 apart), 128 of them every
    2.8125 deg from part +x; the wall's largest distance inside the circle, measured at the
    chords' midpoints of a cross-section, is the sagitta r (1 - cos(pi / 128)): 0.0018 mm for
    the hole, 0.0024 mm for the boss."""
    f = NOMINAL[name]
    r = f["diameter_mm"] / 2.0
    c = np.array(f["center"][:2])
    z = f["center"][2] - 5.0
    sec = MESH.section(plane_origin=[0, 0, z], plane_normal=[0, 0, 1])
    seg = sec.vertices[sec.vertex_nodes][:, :, :2] - c  # (k, 2, 2) pieces of the cross-section
    wall = seg[(np.abs(np.linalg.norm(seg, axis=2) - r) < 0.01).all(axis=1)]
    ends = wall.reshape(-1, 2)
    on = np.abs(np.linalg.norm(ends, axis=1) - r) < F32  # the vertices' edges
    ang = np.unique(np.round(np.degrees(np.arctan2(ends[on, 1], ends[on, 0])) % 360, 4))
    assert np.allclose(ang, np.arange(SEGMENTS) * 360.0 / SEGMENTS, atol=1e-4)
    # the nearest point of each piece to the axis (exact: the projection on it, clamped)
    d = wall[:, 1] - wall[:, 0]
    t = np.clip(-(wall[:, 0] * d).sum(axis=1) / (d * d).sum(axis=1), 0.0, 1.0)
    near = np.linalg.norm(wall[:, 0] + t[:, None] * d, axis=1)
    assert (
        np.abs(np.linalg.norm(ends, axis=1) - r).max()
        <= r * (1 - math.cos(math.pi / SEGMENTS)) + F32
    )
    sag = r - near
    assert sag.max() == pytest.approx(r * (1 - math.cos(math.pi / SEGMENTS)), abs=F32)
    assert sag.max() < 0.005


# ------------------------------------------------------------------------------ the plan


def test_plan_points_lie_on_the_mesh_with_its_normals() -> None:
    """Every touch of the plan is on the mesh: a ray cast along -normal from 7 mm out (the
    touch's start) first meets the mesh at the point, and trimesh's closest point is there too;
    the face it meets has the touch's normal (plane points and single points exactly; on a
    ring, which lies on an edge between two facets, within half a facet's angle)."""
    half_facet = math.pi / SEGMENTS + 1e-5  # float32 normals
    for name, p, n, tol in TOUCHES:
        out = TIP_R + STANDOFF
        loc, _, tri = MESH.ray.intersects_location([p + out * n], [-n], multiple_hits=False)
        assert len(loc) == 1, name
        assert np.linalg.norm(loc[0] - p) < max(tol, 1e-6), (name, p, loc[0])
        assert _distance(p)[0] < tol, (name, p)
        cos = float(MESH.face_normals[tri[0]] @ n)
        assert cos > (math.cos(half_facet) if tol > 1e-6 else 1 - 1e-9), (name, p, cos)
    # each plane feature's points on one face plane: the drawing's
    for f in _features("plane"):
        n, d = PLANES[f["name"]]
        assert np.allclose(np.array(f["points"]) @ n, d, atol=1e-6), f["name"]
        assert len(f["points"]) >= 3


def test_plan_nominals_are_the_drawings() -> None:
    """The relations' nominal values from the drawing and the mesh: step heights along the
    top's normal, the slant's angle between the mesh's face normals, the distance between the
    circles' centres, their diameters and axes."""
    feats = {f["name"]: f for f in PLAN["feature"]}
    assert set(PLANES) == {f["name"] for f in _features("plane")}
    for f in _features("step"):
        a, b = (PLANES[x] for x in f["between"])
        assert f["nominal_mm"] == pytest.approx(a[1] - b[1] * float(a[0] @ b[0]), abs=1e-12)
    for f in _features("angle"):
        a, b = (feats[x]["points"][0] for x in f["between"])
        _, _, ta = MESH.ray.intersects_location(
            [np.add(a, [0, 0, 5])], [[0, 0, -1.0]], multiple_hits=False
        )
        _, _, tb = MESH.ray.intersects_location(
            [np.add(b, [0, 0, 5])], [[0, 0, -1.0]], multiple_hits=False
        )
        na, nb = MESH.face_normals[ta[0]], MESH.face_normals[tb[0]]
        angle = math.degrees(math.acos(min(1.0, float(na @ nb))))
        assert angle == pytest.approx(f["nominal_deg"], abs=1e-4)
    for f in _features("distance"):
        a, b = (np.array(feats[x]["center"][:2]) for x in f["between"])
        assert np.linalg.norm(a - b) == pytest.approx(f["nominal_mm"], abs=1e-12)
    for f in _features("circle|cylinder"):
        drawn = NOMINAL[f["name"]]
        assert f["center"] == drawn["center"] and f["axis"] == drawn["axis"]
        assert f["diameter_mm"] == drawn["diameter_mm"] and f["kind"] == f["name"]
    assert len(feats) == len(PLAN["feature"])  # names unique
    assert len({p["name"] for p in PLAN["point"]} | set(feats)) == len(PLAN["point"]) + len(feats)
    assert PLAN["part"] and (PLAN_FILE.parent / PLAN["part"]).resolve() == STL.resolve()
    assert UNDERSIDE == {"under-lip-1", "under-lip-2"}


def _probe_down_path(p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ball centres along a touch (start to contact, every 0.5 mm) and the stylus's axis
    above them with the probe pointing down (every 0.5 mm up to its 30 mm)."""
    s = np.linspace(0.0, STANDOFF, 11)
    centres = p + (TIP_R + s)[:, None] * n
    up = np.linspace(0.0, STYLUS_LEN, 61)
    stylus = (centres[:, None, :] + up[None, :, None] * np.array([0, 0, 1.0])).reshape(-1, 3)
    return centres, stylus


def test_ball_and_stylus_fit() -> None:
    """At contact the ball (Ø4) touches the mesh at the point and nowhere closer (in the hole
    the faceted wall comes in by 2 (1 - cos(pi / 128)) = 0.0006 mm, the ball's tangency to the
    two facets beside the edge); on the way in from its start 5 mm out it touches nothing; with
    the probe pointing down its stylus (Ø2, 30 mm) keeps clear of the part over the whole touch
    and its top, where the probe's body begins, 5 mm from it (so a hole is touched no deeper
    than the stylus allows); the ball stays 1 mm above the table. The overhang's underside
    needs a tilted probe and is left out of the stylus's checks."""
    facet_in = TIP_R * (1 - math.cos(math.pi / SEGMENTS)) + F32
    for name, p, n, tol in TOUCHES:
        centres, stylus = _probe_down_path(p, n)
        d = _distance(centres)
        assert abs(d[0] - TIP_R) <= (facet_in if tol > 1e-6 else 1e-6), (name, p, d[0])
        assert (d >= TIP_R - facet_in).all(), (name, p, d.min())
        assert (centres[:, 2] >= TIP_R + 1.0).all(), (name, p)  # the ball clear of the table
        if name not in UNDERSIDE:
            ds = _distance(stylus)
            assert ds.min() >= STYLUS_R - 1e-6, (name, p, ds.min())
            body = _distance(centres + [0.0, 0.0, STYLUS_LEN])
            assert body.min() >= BODY_CLEARANCE, (name, p, body.min())


def test_every_touch_is_reachable_with_the_probe_down() -> None:
    """With the part placed as in configs/sim/part.toml, the arm reaches every touch's ball
    centre at contact and at its start with the probe pointing down (but the underside's)."""
    model = load_model()
    world = load_world(world_path("part"))
    base_T_part = world.objects[0].base_T_object
    assert np.allclose(base_T_part, BASE_T_PART, atol=1e-12)
    pts, labels = [], []
    for name, p, n, _ in TOUCHES:
        if name in UNDERSIDE:
            continue
        for s in (0.0, STANDOFF):
            pts.append(D.apply(base_T_part, p + (TIP_R + s) * n)[0])
            labels.append(f"{name} at {np.round(p, 3).tolist()}")
    assert len(pts) == 2 * (len(TOUCHES) - len(UNDERSIDE)) == 2 * 48
    check_reachable(model, np.array(pts), "the test part", approach=(0.0, 0.0, -1.0), labels=labels)


# ------------------------------------------------------------------------------ the worlds


def _box_distance(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance (mm) of points from an axis-aligned box (0 inside)."""
    return np.linalg.norm(np.maximum(0.0, np.maximum(lo - points, points - hi)), axis=1)


def test_worlds_place_the_part_and_the_clamp() -> None:
    """``part`` and ``part_obstacle`` place the part alike; the clamp is the drawing's box in
    the part frame, 2 mm off the part, standing in the way of the point "front" only: its start
    ball and the way down to it from above meet the clamp, and no other touch's ball or stylus
    (probe down) does."""
    plain, obst = load_world(world_path("part")), load_world(world_path("part_obstacle"))
    assert [o.name for o in plain.objects] == ["part"]
    assert [o.name for o in obst.objects] == ["part", "clamp"]
    assert np.allclose(plain.objects[0].triangles, obst.objects[0].triangles)
    assert np.allclose(D.apply(BASE_T_PART, MESH.triangles.reshape(-1, 3)).reshape(-1, 3, 3),
                       plain.objects[0].triangles, atol=1e-4)  # fmt: skip
    lo, hi = np.array(NOMINAL["clamp"]["min_mm"]), np.array(NOMINAL["clamp"]["max_mm"])
    clamp = D.apply(D.invert(BASE_T_PART), obst.objects[1].triangles.reshape(-1, 3))
    assert np.allclose(clamp.min(axis=0), lo, atol=1e-4)
    assert np.allclose(clamp.max(axis=0), hi, atol=1e-4)
    # the clamp's surface keeps 2 mm from the part (its face y = -2 against the side y = 0)
    gap = _distance(np.array(trimesh.creation.box(bounds=[lo, hi]).sample(2000, seed=1)))
    assert gap.min() == pytest.approx(2.0, abs=1e-6)
    blocked = set()
    for name, p, n, _ in TOUCHES:
        if name in UNDERSIDE:
            continue
        centres, stylus = _probe_down_path(p, n)
        start = centres[-1]
        down = start + np.linspace(0.0, 40.0, 161)[:, None] * np.array([0, 0, 1.0])
        if (_box_distance(np.vstack([centres, down]), lo, hi) < TIP_R).any() or (
            _box_distance(stylus, lo, hi) < STYLUS_R
        ).any():
            blocked.add(name)
    assert blocked == {"front"}
    front = next(np.array(p["at"]) + (TIP_R + STANDOFF) * np.array(p["normal"])
                 for p in PLAN["point"] if p["name"] == "front")  # fmt: skip
    assert _box_distance(front[None], lo, hi)[0] == 0.0  # the start is inside the clamp


def test_new_files_are_package_data() -> None:
    """A non-editable install carries the worlds and meshes: they match pyproject's
    package-data globs (configs/sim is aracmm/data/sim)."""
    py = tomllib.loads((ROOT / "pyproject.toml").read_text())
    globs = py["tool"]["setuptools"]["package-data"]["aracmm"]
    for rel in ("sim/part.toml", "sim/part_obstacle.toml", "sim/meshes/inspection_part.stl",
                "sim/meshes/inspection_clamp.stl"):  # fmt: skip
        assert (ROOT / "aracmm" / "data" / rel).is_file(), rel
        assert any(fnmatch.fnmatch(f"data/{rel}", g) for g in globs), rel
    assert world_path("part") == ROOT / "aracmm" / "data" / "sim" / "part.toml"


# ------------------------------------------------------------------------------ alignment


@pytest.mark.parametrize("world", ["part", "part_obstacle"])
def test_321_finds_the_worlds_placement(tmp_path: Path, world: str) -> None:
    """``aracmm align examples/inspect/part_321.toml`` on the ideal simulator finds the part
    where the world put it: every corner of its bounding box within 0.1 mm, the rotation
    within 0.05 deg (vernier touches; measured 0.015 mm and 0.0074 deg). The clamp of
    part_obstacle is not in the alignment's way."""
    out = tmp_path / "part.frame.json"
    r = CliRunner().invoke(
        main_group,
        ["align", str(ALIGN_PLAN), "-o", str(out), "--port", f"sim://?world={world}"],
        catch_exceptions=False,
    )
    assert r.exit_code == 0, r.stderr
    data = json.loads(out.read_text())
    assert data["method"] == "3-2-1" and len(data["residuals_mm"]) == 6
    found = A.load_part_frame(out)
    truth = D.invert(BASE_T_PART)
    err = D.pose_error(found, truth, CORNERS)
    dr = found[:3, :3] @ BASE_T_PART[:3, :3]
    angle = math.degrees(math.acos(min(1.0, (np.trace(dr) - 1.0) / 2.0)))
    assert err.max() < 0.1 and angle < 0.05, (err.max(), angle)
    assert err.max() > 1e-4  # the simulated steps are seen: not a copy of the truth
