"""``examples/reproduce_calibration.py``'s own arithmetic: the 3-2-1 block's corner error from
a part frame, and the report's count of arms within twice their single-point figure (the
runs themselves take minutes per arm: docs/calibration.md)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from aracmm import transforms as tf
from aracmm.compare import datum as D

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "examples"))
import reproduce_calibration as R  # noqa: E402

#: configs/sim/block.toml's placement, written out independently of the script
BASE_T_PART = tf.pose(np.array([280.0, -40.0, 0.0]), np.radians([0.0, 0.0, 15.0]))[0]


def test_block_corners_of_the_true_frame_and_of_known_errors():
    truth = D.invert(BASE_T_PART)
    assert R.block_corners_mm({"part_T_base": truth.tolist()}) == pytest.approx(0.0, abs=1e-9)
    # the part frame moved by 0.1 mm along x: every corner 0.1 mm off
    moved = truth.copy()
    moved[0, 3] += 0.1
    assert R.block_corners_mm({"part_T_base": moved.tolist()}) == pytest.approx(0.1, abs=1e-9)
    # turned by a small angle about the part's z axis through its origin: the farthest corner
    # in the xy plane, (80, 50), moves by its distance times the angle
    a = 1e-3
    turn = np.eye(4)
    turn[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    got = R.block_corners_mm({"part_T_base": (turn @ truth).tolist()})
    assert got == pytest.approx(2 * np.sin(a / 2) * np.hypot(80.0, 50.0), rel=1e-9)


def test_report_counts_the_arms_within_twice_their_single_point_figure():
    rows = [
        {"seed": 1, "rezeroed": {"block_corners_mm": 0.10, "point_max_dev_mm": 0.06}},
        {"seed": 2, "rezeroed": {"block_corners_mm": 0.15, "point_max_dev_mm": 0.05}},
        {"seed": 3, "rezeroed": {"block_error": "refused"}},
    ]
    text = R.report(rows, "realistic", quick=True)
    assert "rezeroed 1 of 2 (worst 1.50 of it)" in text
    assert "| 3 |" in text and "failed" in text
    # a figure not measured is a dash, not a failure
    row3 = next(ln for ln in text.splitlines() if ln.startswith("| 3 |"))
    assert row3.count("failed") == 1 and row3.count("-") == 11
