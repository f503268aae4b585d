"""Solve the probe-down inverse kinematics over the paper's 20 x 25 grid at 6 mm pitch.

python examples/ik_grid.py [--corner X Y Z]
"""

from __future__ import annotations

import argparse

import numpy as np

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.config import load_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corner", nargs=3, type=float, default=(260.0, -75.0, 60.0))
    args = ap.parse_args()
    kin = load_model().kinematics
    x0, y0, z0 = args.corner
    xs, ys = np.meshgrid(x0 + 6.0 * np.arange(25), y0 + 6.0 * np.arange(20), indexing="ij")
    pts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z0)], axis=1)
    res = K.ik(kin, tf.approach_poses(pts, [0, 0, -1]))
    if not res.ok.all():
        bad = pts[~res.ok][0]
        raise SystemExit(f"{(~res.ok).sum()} grid points unreachable, first at {bad}")
    q = np.degrees(res.joints)
    print(f"{len(pts)} points, all reachable; branch {K.BRANCH_NAMES[res.branch[0]]}")
    for j in range(6):
        print(f"J{j + 1}: {q[:, j].min():8.2f} .. {q[:, j].max():8.2f} deg")
    ic = K.inverse_condition(kin, res.joints)
    print(f"conditioning (1/cond): min {ic.min():.3f}, median {np.median(ic):.3f}")


if __name__ == "__main__":
    main()
