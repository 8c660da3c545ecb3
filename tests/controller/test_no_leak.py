"""The controller sees only its model: one model, two different plants, and everything the
controller computes from the same measured data is bit-identical."""
from __future__ import annotations

import numpy as np

from controller.hiloc import HILOC, HILOCSettings
from harness.bench.lqr import LQRSetup
from harness.inprocess import LTIPlant, simulate_trial
from plants.lti import LTISystem


def _sweep_and_policy(prob, model, X, U):
    h = HILOC(prob, model, settings=HILOCSettings(max_trials=5))
    h.finish_trial(X, U)                 # trial 0 (u = 0), measured on some plant
    policy = h.next_policy()             # the first offline sweep along it, and its QP
    x = X[:-1] + 0.05
    return h.sweep, np.array([policy(j, x[j]) for j in range(prob.N)]), h.outcomes[0].cost


def test_lqr_controller_is_the_same_for_two_plants_with_one_model():
    setup = LQRSetup(n=6)
    fam, _ = setup.build()
    s1, s2 = 0.3, 0.1
    model = fam.model(s1)
    # a second plant whose model at s2 is exactly the first one's at s1
    other = LTISystem(model.A - s2 * np.eye(6), model.B / (1.0 - s2))
    np.testing.assert_array_equal(other.A + s2 * np.eye(6), model.A)
    prob_a, mod_a = setup.controller(model)
    prob_b, mod_b = setup.controller(LTISystem(other.A + s2 * np.eye(6), (1.0 - s2) * other.B))
    X, U = simulate_trial(LTIPlant(fam.true, prob_a.dt, prob_a.x0), lambda j, x: np.zeros(6), prob_a)
    (sw_a, u_a, c_a), (sw_b, u_b, c_b) = (_sweep_and_policy(prob_a, mod_a, X, U),
                                          _sweep_and_policy(prob_b, mod_b, X, U))
    for f in ("H", "K", "h", "P", "p"):
        np.testing.assert_array_equal(getattr(sw_a, f), getattr(sw_b, f))
    np.testing.assert_array_equal(u_a, u_b)
    assert c_a == c_b
    # ... and the truth differs: the evaluation problem is not the controller's
    _, truth_a = setup.build()
    assert not np.array_equal(truth_a.Qd, prob_a.Qd)


def test_arm_controller_ignores_the_plant_section():
    from harness.config import Config

    base = Config().with_overrides(task={"T": 0.1})
    other = base.with_overrides(plant={"params": {"m_ee": 0.3, "b1": 0.02}, "encoder_noise": 1e-3})
    (pa, ma), (pb, mb) = (base.make_problem(), base.make_model()), (other.make_problem(), other.make_model())
    rng = np.random.default_rng(0)
    U = 0.05 * rng.standard_normal((pa.N, 3))
    X = ma.rollout(pa.x0, U) + 1e-3 * rng.standard_normal((pa.N + 1, 6))
    (sw_a, u_a, c_a), (sw_b, u_b, c_b) = _sweep_and_policy(pa, ma, X, U), _sweep_and_policy(pb, mb, X, U)
    for f in ("H", "K", "h", "P", "p"):
        np.testing.assert_array_equal(getattr(sw_a, f), getattr(sw_b, f))
    np.testing.assert_array_equal(u_a, u_b)
    assert c_a == c_b
