"""A contact's bracket (ArmMachine.contact_bracket_mm): how far apart along the approach the
two step states are between which the contact lies; the calibration weights each touch by it
(docs/calibration.md, "Touches weighted by their brackets")."""

from __future__ import annotations

import numpy as np
import pytest

from aracmm.config import load_model
from aracmm.errors import AracmmError
from aracmm.machine import machine_session
from aracmm.procedures.probe_point import ProbePointSettings, run_probe_point


def _top(u: float, v: float) -> tuple[float, float, float]:
    """A point (mm) on the simulated block's top (configs/sim/block.toml: its corner at
    (280, -40), turned 15 deg about z, 40 mm high), ``u``, ``v`` along its edges."""
    c, s = np.cos(np.radians(15.0)), np.sin(np.radians(15.0))
    return (280.0 + u * c - v * s, -40.0 + u * s + v * c, 40.0)


@pytest.mark.parametrize("uv", [(20.0, 10.0), (45.0, 25.0), (70.0, 40.0)])
def test_the_ideal_contact_lies_within_half_its_bracket(uv: tuple[float, float]) -> None:
    """On the ideal block's top, straight down: the reported ball centre is within half the
    bracket of the face offset by the tip radius, for the ordinary touch and the vernier one,
    and the vernier's bracket (where it refined the touch) is a fraction of the ordinary's."""
    model = load_model()
    r = model.probe.effective_tip_radius_mm
    got = []
    for fine in (False, True):
        s = ProbePointSettings(model, _top(*uv), (0.0, 0.0, -1.0), vernier=fine, tip_radius_mm=r)
        with machine_session("sim://?world=block", model, approach=(0.0, 0.0, -1.0)) as m:
            centre = run_probe_point(m, s).centres[0]
            b = m.contact_bracket_mm()
            kept = m.vernier_kept
        err = centre[2] - (40.0 + r)
        assert 0.0 < b < 0.3
        assert abs(err) <= b / 2.0 + 1e-6, (err, b)
        got.append((b, kept))
    (plain, _), (fine_b, kept) = got
    if kept == 0:
        assert fine_b <= 0.025 < plain


def test_a_bracket_before_any_contact_is_refused() -> None:
    model = load_model()
    with machine_session("sim://?world=block", model) as m:
        with pytest.raises(AracmmError, match="no contact"):
            m.contact_bracket_mm()
