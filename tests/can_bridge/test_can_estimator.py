"""Angle unwrapping and the velocity estimators (pure computation)."""
from __future__ import annotations

import math

import pytest

from can_bridge.wire import codec
from can_bridge.master.estimator import AlphaBeta, Unwrapper, make_estimator

T = 1e-3


def test_unwrap_across_pi_and_through_full_turns():
    u = Unwrapper(1)
    u.reset([math.pi - 0.01])
    q = [u.update(0, codec.angle_to_counts(a)) for a in
         [math.pi - 0.01 + 0.002 * k for k in range(5000)]]   # 10 rad: 1.6 turns
    for k, v in enumerate(q):
        assert abs(v - (math.pi - 0.01 + 0.002 * k)) <= codec.COUNT / 2 + 1e-12


def test_first_reading_lands_on_the_branch_nearest_the_hint():
    u = Unwrapper(3)
    u.reset([-math.pi / 4, 2 * math.pi, -2 * math.pi + 0.1])
    c = codec.angle_to_counts
    assert u.update(0, c(-math.pi / 4)) == pytest.approx(-math.pi / 4, abs=codec.COUNT)
    assert u.update(1, c(0.0)) == pytest.approx(2 * math.pi, abs=codec.COUNT)
    assert u.update(2, c(0.1)) == pytest.approx(-2 * math.pi + 0.1, abs=codec.COUNT)


def test_mounting_offset():
    u = Unwrapper(1, offset=[0.5])
    u.reset([0.0])
    assert u.update(0, codec.angle_to_counts(0.2, 0.5)) == pytest.approx(0.2, abs=codec.COUNT)


def test_alpha_beta_gains_are_critically_damped():
    e = AlphaBeta(T, bandwidth=20.0)
    p = math.exp(-2 * math.pi * 20.0 * T)
    # error dynamics z^2 - (2 - a - b) z + (1 - a) = (z - p)^2
    assert 1 - e.alpha == pytest.approx(p * p)
    assert 2 - e.alpha - e.beta == pytest.approx(2 * p)


@pytest.mark.parametrize("name", ["alpha-beta", "lowpass"])
def test_tracks_a_quantised_ramp_without_bias(name):
    e = make_estimator(name, T, 20.0, n=1)
    u = Unwrapper(1)
    u.reset([0.0])
    v_true = 0.7
    vs = []
    for k in range(3000):
        z = u.update(0, codec.angle_to_counts(v_true * k * T))
        vs.append(e.update(0, z)[1])
    tail = vs[1000:]
    assert sum(tail) / len(tail) == pytest.approx(v_true, abs=2e-3)
    assert max(abs(v - v_true) for v in tail) < 0.2   # a raw difference jumps 1.5 rad/s


def test_invalid_reading_predicts_only():
    e = AlphaBeta(T, 20.0, n=1)
    for k in range(2000):
        e.update(0, 0.5 * k * T)
    q_before, v_before = e.q[0], e.v[0]
    q, v = e.update(0, None)
    assert v == v_before and q == pytest.approx(q_before + T * v_before)


def test_first_update_without_reading_is_nan():
    q, v = AlphaBeta(T, n=1).update(0, None)
    assert math.isnan(q) and math.isnan(v)


def test_unknown_estimator():
    with pytest.raises(ValueError, match="expected one of"):
        make_estimator("kalman9000", T)
    with pytest.raises(ValueError):
        make_estimator("alpha-beta", T, position="sideways")
