"""Build the CAD model of the machined test part (issue 19) and the clamp of its obstacle world.

Regenerate (from the repository root, the venv active; manifold3d is a dev tool, not a
dependency of aracmm: the STL files are committed)::

    pip install manifold3d
    python tools/make_inspection_part.py

It reads the nominal geometry from ``examples/inspect/part_nominal.toml`` (part frame, mm) and
writes, as binary STL in that frame:

- ``configs/sim/meshes/inspection_part.stl``: the part (a 100 x 60 x 30 mm block with a
  through hole, a boss, a step, a slanted face, a pocket and an overhang);
- ``configs/sim/meshes/inspection_clamp.stl``: the clamp of the world ``part_obstacle``, a box
  with a corner at its origin (the world places it).

The solid is made by constructive solid geometry with manifold3d, so the mesh is watertight
and its triangles are wound with outward normals. The hole and the boss are 128-gons with a
vertex at 0 deg (part +x) on the nominal circle; their faceting error (the sagitta
``r (1 - cos(pi / 128))``) is 0.0018 mm for the hole and 0.0024 mm for the boss, and a touch
planned every 2.8125 deg from +x (22.5 deg + k 45 deg among them) lies exactly on a vertex.
``--check`` compares the files with a fresh build instead of writing them (exit 1 if they
differ).
"""

from __future__ import annotations

import argparse
import math
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
NOMINAL = ROOT / "examples" / "inspect" / "part_nominal.toml"
PART_STL = ROOT / "configs" / "sim" / "meshes" / "inspection_part.stl"
CLAMP_STL = ROOT / "configs" / "sim" / "meshes" / "inspection_clamp.stl"
#: How far a cutting tool reaches past the faces it cuts (mm): no coplanar booleans.
OVER = 1.0


def _box(m3d: Any, lo: Any, hi: Any) -> Any:
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    return m3d.Manifold.cube(tuple(hi - lo)).translate(tuple(lo))


def _cylinder(m3d: Any, centre_xy: Any, z0: float, z1: float, d: float, n: int) -> Any:
    c = m3d.Manifold.cylinder(z1 - z0, d / 2.0, d / 2.0, n)
    return c.translate((float(centre_xy[0]), float(centre_xy[1]), z0))


def build_part(nominal: dict[str, Any]) -> Any:
    """The test part as a manifold3d ``Manifold`` (part frame, mm)."""
    import manifold3d as m3d

    n = int(nominal["mesh"]["segments"])
    sx, sy, sz = nominal["block"]["size_mm"]
    part = _box(m3d, (0, 0, 0), (sx, sy, sz))
    # the step: the ledge along y = 0
    ledge = nominal["ledge"]
    part -= _box(m3d, (-OVER, -OVER, ledge["top_z_mm"]), (sx + OVER, ledge["width_mm"], sz + OVER))
    # the overhang: the lip along y = 60 (overlapping the block by OVER, flush with its top)
    lip = nominal["overhang"]
    lo, hi = np.array(lip["min_mm"]), np.array(lip["max_mm"])
    part += _box(m3d, lo - [0, OVER, 0], hi)
    # the slanted face at the far end: keep n . p <= n . edge
    a = math.radians(nominal["slant"]["angle_deg"])
    normal = np.array([math.sin(a), 0.0, math.cos(a)])
    offset = float(normal @ np.array(nominal["slant"]["edge"]))
    part = part.trim_by_plane(tuple(-normal), -offset)
    # the through hole
    hole = nominal["hole"]
    part -= _cylinder(m3d, hole["center"], -OVER, sz + OVER, hole["diameter_mm"], n)
    # the boss on the top (its foot sunk OVER into the block)
    boss = nominal["boss"]
    top = boss["center"][2]
    part += _cylinder(
        m3d, boss["center"], top - boss["height_mm"] - OVER, top, boss["diameter_mm"], n
    )
    # the pocket
    pocket = nominal["pocket"]
    part -= _box(m3d, pocket["min_mm"], np.array(pocket["max_mm"]) + [0, 0, OVER])
    return part


def build_clamp(nominal: dict[str, Any]) -> Any:
    """The obstacle's box with a corner at its origin (its own frame, mm)."""
    import manifold3d as m3d

    c = nominal["clamp"]
    return _box(m3d, (0, 0, 0), np.array(c["max_mm"]) - np.array(c["min_mm"]))


def stl_bytes(solid: Any) -> bytes:
    """The binary STL of a manifold (aracmm's writer)."""
    from aracmm.io import stl_bytes as to_bytes

    mesh = solid.to_mesh64() if hasattr(solid, "to_mesh64") else solid.to_mesh()
    verts = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    return to_bytes(verts, faces, name="aracmm inspection part")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="compare with the files, write nothing")
    args = ap.parse_args(argv)
    nominal = tomllib.loads(NOMINAL.read_text(encoding="utf-8"))
    outputs = {PART_STL: build_part(nominal), CLAMP_STL: build_clamp(nominal)}
    differ = False
    for path, solid in outputs.items():
        data = stl_bytes(solid)
        if args.check:
            same = path.exists() and path.read_bytes() == data
            differ |= not same
            print(f"{path.relative_to(ROOT)}: {'up to date' if same else 'DIFFERS'}")
        else:
            path.write_bytes(data)
            print(
                f"{path.relative_to(ROOT)}: {solid.num_tri()} triangles, "
                f"volume {solid.volume():.4f} mm^3"
            )
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
