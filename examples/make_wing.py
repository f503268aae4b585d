"""Write the NACA 6409 test wing of the paper (chord 140 mm, span 150 mm) as a binary STL.

    python examples/make_wing.py                      # examples/wing/naca6409.stl (5276 faces)
    python examples/make_wing.py --n-chord 1000 --n-span 250 -o /tmp/wing_fine.stl  # ~1e6 faces

The wing's frame (see aracmm.shapes.naca4_wing): chord along +x from the leading edge at x = 0
to the trailing edge at x = chord, span along +y from 0 to span, upper surface facing +z and
the lowest point of the section on z = 0 (it rests on a table at z = 0). The nose bulges
0.046 mm ahead of x = 0 (the camber tilts the leading-edge circle); the chord line lies at
z = 1.678 mm and the highest point at z = 16.222 mm. Closed trailing edge, cosine spacing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from aracmm import io
from aracmm.shapes import naca4_chordal_error, naca4_wing

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--code", default="6409", help="NACA 4-digit code (default 6409)")
    ap.add_argument("--chord", type=float, default=140.0, help="chord, mm (default 140)")
    ap.add_argument("--span", type=float, default=150.0, help="span, mm (default 150)")
    ap.add_argument("--n-chord", type=int, default=120, help="intervals per surface (120)")
    ap.add_argument("--n-span", type=int, default=10, help="intervals along the span (10)")
    ap.add_argument("--ascii", action="store_true", help="write ASCII STL")
    ap.add_argument("-o", "--out", type=Path, default=HERE / "wing" / "naca6409.stl")
    args = ap.parse_args()
    wing = naca4_wing(args.code, args.chord, args.span, args.n_chord, args.n_span)
    assert wing.is_watertight() and wing.volume > 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    io.write_stl(args.out, wing.vertices, wing.faces, ascii=args.ascii, name=f"naca{args.code}")
    lo, hi = wing.bounds
    print(
        f"{args.out}: NACA {args.code}, {len(wing.faces)} triangles, watertight, "
        f"volume {wing.volume:.1f} mm^3, area {wing.area:.1f} mm^2, bounds "
        f"x {lo[0]:.3f}..{hi[0]:.3f} y {lo[1]:.3f}..{hi[1]:.3f} z {lo[2]:.3f}..{hi[2]:.3f} mm, "
        f"chordal error <= {naca4_chordal_error(args.code, args.chord, args.n_chord) * 1000:.1f} um"
    )


if __name__ == "__main__":
    main()
