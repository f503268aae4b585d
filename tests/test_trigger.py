"""The trigger lag (aracmm.trigger): the correction, the fit of interval-censored offsets
against a linear program's feasible set and a brute-force posterior, and the speed at a
latched state against the plan's own speed."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.config import load_model
from aracmm.motion import plan_line
from aracmm.trigger import (
    TriggerLagError,
    _log_interval_prob,
    contact_speed_mm_s,
    fit_lag,
    lag_correction_mm,
)


def intervals(rng, places, per_speed, tau, speeds=(5.0, 30.0), noise=0.0, b=(0.04, 0.2)):
    """Offsets ``c_g + tau v + noise`` seen through brackets of random width and phase (the
    step grid falling differently at every search)."""
    lo, hi, v, g = [], [], [], []
    for j in range(places):
        c = rng.uniform(-0.05, 0.05)
        for sp in speeds:
            for _ in range(per_speed):
                t = c + tau * sp + rng.normal(0.0, noise) if noise else c + tau * sp
                w = rng.uniform(*b)
                a = t - rng.uniform() * w
                lo.append(a)
                hi.append(a + w)
                v.append(sp)
                g.append(j)
    return np.array(lo), np.array(hi), np.array(v), np.array(g)


def feasible_tau(lo, hi, v, g):
    """The smallest and largest tau for which every interval holds its offset (a linear
    program over tau and one offset per place): an independent bound on the fit."""
    places = np.unique(g)
    n = 1 + len(places)
    a_ub, b_ub = [], []
    for i in range(len(v)):
        row = np.zeros(n)
        row[0] = v[i]
        row[1 + int(np.searchsorted(places, g[i]))] = 1.0
        a_ub += [row, -row]
        b_ub += [hi[i], -lo[i]]
    out = []
    for sign in (1.0, -1.0):
        cost = np.zeros(n)
        cost[0] = sign
        r = linprog(cost, A_ub=np.array(a_ub), b_ub=np.array(b_ub), bounds=[(None, None)] * n)
        assert r.status == 0
        out.append(float(r.x[0]))
    return out[0], out[1]


def test_the_correction_is_the_extra_travel_at_speed():
    assert lag_correction_mm(0.0005, 30.0, 5.0) == pytest.approx(0.0125)
    assert lag_correction_mm(0.0005, 5.0, 5.0) == 0.0
    assert lag_correction_mm(0.0005, 2.0, 5.0) == pytest.approx(-0.0015)  # slower: less deep
    assert lag_correction_mm(0.0, 30.0, 5.0) == 0.0


@pytest.mark.parametrize("seed", range(6))
def test_without_noise_the_fit_lies_in_the_feasible_set_and_near_the_truth(seed):
    rng = np.random.default_rng(seed)
    lo, hi, v, g = intervals(rng, 4, 10, 0.0005)
    t_min, t_max = feasible_tau(lo, hi, v, g)
    assert t_min <= 0.0005 <= t_max
    f = fit_lag(lo, hi, v, g, sigma_mm=1e-3)
    assert t_min - 1e-5 <= f.lag_s <= t_max + 1e-5
    assert abs(f.lag_s - 0.0005) < 0.5 * (t_max - t_min) + 1e-5
    assert f.inconsistent == 0


def test_the_error_shrinks_with_the_searches_and_the_uncertainty_is_honest():
    """Over many draws the fit is unbiased to within its scatter, the scatter shrinks as more
    searches are made, and the stated standard deviation matches the scatter (within a
    factor of two)."""
    rms, sds = [], []
    for per in (5, 15):
        errs, sd = [], []
        for seed in range(16):
            lo, hi, v, g = intervals(np.random.default_rng(100 + seed), 4, per, 0.0005,
                                     noise=0.002)  # fmt: skip
            f = fit_lag(lo, hi, v, g)
            errs.append(f.lag_s - 0.0005)
            sd.append(f.lag_sd_s)
        e = np.array(errs)
        rms.append(float(np.sqrt(np.mean(e**2))))
        sds.append(float(np.median(sd)))
        assert abs(e.mean()) < 3.0 * e.std() / math.sqrt(len(e)) + 2e-5
        assert 0.5 < sds[-1] / rms[-1] < 2.0
    assert rms[1] < 0.6 * rms[0]


def test_the_fit_matches_a_brute_force_posterior():
    """A second implementation: the posterior mean of tau from one dense grid over tau and
    the single place's offset, no zooming."""
    rng = np.random.default_rng(7)
    lo, hi, v, _ = intervals(rng, 1, 8, 0.0008, noise=0.002)
    sigma = 0.004
    taus = np.linspace(-0.004, 0.006, 501)
    cs = np.linspace(-0.4, 0.4, 1001)
    ll = np.zeros((len(taus), len(cs)))
    for i in range(len(v)):
        ll += _log_interval_prob(lo[i : i + 1], hi[i : i + 1], cs[None, :] + taus[:, None] * v[i],
                                 sigma)  # fmt: skip
    w = np.exp(ll - ll.max()).sum(axis=1)
    brute = float((w * taus).sum() / w.sum())
    f = fit_lag(lo, hi, v, None, sigma_mm=sigma)
    assert f.lag_s == pytest.approx(brute, abs=2e-5)


@settings(max_examples=15, deadline=None)
@given(shift=st.floats(-5.0, 5.0), seed=st.integers(0, 1000))
def test_moving_one_place_changes_nothing(shift, seed):
    """Each place has an offset of its own: moving all of one place's intervals by the same
    amount (another reference point there) leaves the lag as it was."""
    lo, hi, v, g = intervals(np.random.default_rng(seed), 3, 5, 0.0005, noise=0.001)
    a = fit_lag(lo, hi, v, g)
    moved = np.where(g == 1, shift, 0.0)
    b = fit_lag(lo + moved, hi + moved, v, g)
    assert b.lag_s == pytest.approx(a.lag_s, abs=2e-6)


def test_too_little_is_refused():
    lo, hi, v, g = intervals(np.random.default_rng(1), 2, 5, 0.0005)
    with pytest.raises(TriggerLagError, match="three touches or more"):
        fit_lag(lo[v == 5.0], hi[v == 5.0], v[v == 5.0])  # one speed
    with pytest.raises(TriggerLagError, match="three touches or more"):
        fit_lag(lo[:2], hi[:2], v[:2])
    with pytest.raises(TriggerLagError, match="same length"):
        fit_lag(lo, hi[:-1], v)
    with pytest.raises(TriggerLagError, match="noise scale"):
        fit_lag(lo, hi, v, g, sigma_mm=0.0)


def test_the_speed_at_a_latched_state_is_the_plans():
    """Along a 20 mm/s line, a state in the cruise is latched at 20 mm/s, one in the first
    segment of the ramp far slower; a state off the plan has no speed."""
    model = load_model()
    kin = model.kinematics
    start = np.array([300.0, 0.0, 80.0])
    q0 = K.ik(kin, tf.approach_poses(start[None], np.array([0.0, 0.0, -1.0]))).joints[0]
    t = K.fk(kin, q0[None])[0].copy()
    t[2, 3] -= 30.0
    plan = plan_line(model, q0, t, speed_mm_s=20.0)
    states = np.asarray(plan.start_steps) + np.cumsum(np.asarray(plan.steps), axis=0)
    mid = states[len(states) // 2]
    assert contact_speed_mm_s(kin, plan, mid) == pytest.approx(20.0, rel=0.01)
    assert contact_speed_mm_s(kin, plan, states[0]) < 10.0
    assert math.isnan(contact_speed_mm_s(kin, plan, states[0] + 1000))
