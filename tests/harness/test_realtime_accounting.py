"""Real-time deadline accounting with injected, deterministic delays: what is asserted never
depends on the host's punctuality (a loaded machine may miss more steps; these tests only
assert the steps they made late, and the rule that refuses a trial, on synthetic data).

Why the injected steps are deterministic: SYNC j leaves no earlier than t0 + jT, so a policy
that sleeps 3 periods at step j returns after t0 + (j+3)T, past its deadline t0 + (j+1)T
(POLICY_LATE); SYNCs j+1 and j+2 then leave at or after their own deadlines, so both miss
through the controller's own lateness (SYNC_LATE: not the device's), whatever the load.
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from can_bridge.wire.record import MissReason, RunRecord
from can_bridge.rig import open_rig, rig_for
from can_bridge.wire.settings import WireSettings
from harness.log.analyze import open_log, summarize
from harness.config import Config
from harness.session import Session, too_many_missed
from harness.trial import TrialData
from plants.errors import UserError
from plants.params import X0

DELAY_AT = (10, 20, 30)


def quiet(*_):
    pass


def patient_wire() -> dict:
    """Wire settings under which only the injected delays matter: a loaded host's stalls
    neither fault the drives (heartbeat) nor abort the run."""
    extra = {"heartbeat_timeout_ms": 60000} if "heartbeat_timeout_ms" in WireSettings.field_names() else {}
    return {"timing": "realtime", **extra}


def patient_spec(spec):
    """The rig of `spec` with the stand-in's and the controller's patience raised: a stalled
    host then only adds misses, it never faults the drives (RPDO or SYNC loss) or aborts."""
    from can_bridge.rig import PlantProcess, RigSpec

    changes = {"rpdo_timeout": 100000,
               "controller": {**spec.controller, "max_missed": 10**6, "sdo_timeout": 10.0}}
    if "plant_options" in RigSpec.__dataclass_fields__ and "sync_loss_cycles" in PlantProcess.__dataclass_fields__:
        changes["plant_options"] = {**spec.plant_options, "sync_loss_cycles": 10**6}
    return replace(spec, **changes)


class LatePolicy:
    """Zero torque; sleeps `periods` at the first call at or after each step in `at`
    (a step whose answer came late has no policy call) and records where it did."""

    updates = None

    def __init__(self, period: float, at=DELAY_AT, periods: float = 3.0, inner=None):
        self.period, self.todo, self.periods, self.inner = period, list(at), periods, inner
        self.delayed: list[int] = []

    def __call__(self, j, x):
        if self.todo and j >= self.todo[0]:
            while self.todo and j >= self.todo[0]:
                self.todo.pop(0)
            self.delayed.append(j)
            time.sleep(self.periods * self.period)
        return np.zeros(3) if self.inner is None else self.inner(j, x)


def check_late_steps(reasons: np.ndarray, delayed: list[int]) -> None:
    """A delayed policy call is the controller's miss, and so are the SYNCs it holds back;
    a loaded host may have held the step's own SYNC back already (SYNC_LATE: the
    controller's too), and then the loop's schedule decides what follows."""
    for j in delayed:
        after = [MissReason(r) for r in reasons[j + 1:j + 4]]
        assert not any(r.device for r in after), (j, after)
        if reasons[j] == MissReason.POLICY_LATE:
            assert MissReason.SYNC_LATE in after, (j, after)
        else:
            assert reasons[j] == MissReason.SYNC_LATE, (j, MissReason(reasons[j]).name)


def test_injected_policy_delays_are_policy_late_misses_and_counted(virtual_bus):
    spec = patient_spec(rig_for(virtual_bus, wire=patient_wire()))
    with open_rig(spec) as rig:
        rig.ctl.reset_plant(X0)
        policy = LatePolicy(rig.ctl.period)
        rec = rig.ctl.run(policy, 300, timing="realtime", x0_hint=X0)
    assert not rec.aborted, rec.abort_reason
    # [10, 20, 30] on a quiet host; later steps where answers came late (no policy call)
    assert policy.delayed and policy.delayed[0] >= DELAY_AT[0]
    check_late_steps(rec.miss_reason, policy.delayed)       # at least these, with these reasons
    np.testing.assert_array_equal(rec.miss, rec.miss_reason != MissReason.NONE)
    s = rec.summary()
    assert s["misses"] == int(rec.miss.sum()) == sum(s["miss_reasons"].values())
    late = int(np.count_nonzero(rec.miss_reason == MissReason.POLICY_LATE))
    assert s["miss_reasons"][MissReason.POLICY_LATE.text] == late >= len(policy.delayed)
    # the late setpoints went out after the next SYNC, never in their own cycle
    for j in policy.delayed:
        assert rec.t_sent[j] > rec.t0 + (j + 1) * rec.period


def late_session(tmp_path, virtual_bus, monkeypatch, at, trials=2):
    """A real-time HIL-OC session whose policies are late at `at`; never refused."""
    import harness.session as session

    real_build = session.build_method
    delayed = []

    def build(config, problem, model, cache):
        method = real_build(config, problem, model, cache)
        next_policy = method.next_policy

        def late_policy():
            p = LatePolicy(problem.dt, at, inner=next_policy())
            p.updates = p.inner.updates
            delayed.append(p.delayed)
            return p
        method.next_policy = late_policy
        return method

    monkeypatch.setattr(session, "build_method", build)
    real_spec = Config.rig_spec
    monkeypatch.setattr(Config, "rig_spec", lambda self, truth=True: patient_spec(real_spec(self, truth)))
    cfg = Config().with_overrides(task={"T": 0.2}, method={"max_trials": trials},
                                  wire={"bus": virtual_bus, "max_missed_fraction": 1.0, **patient_wire()},
                                  output={"dir": str(tmp_path), "name": "rt"})
    res = Session(cfg, out=quiet).run()
    return res, open_log(res.path), delayed


def test_a_session_logs_the_injected_misses(tmp_path, virtual_bus, monkeypatch):
    res, log, delayed = late_session(tmp_path, virtual_bus, monkeypatch, DELAY_AT)
    trials = log.trials()
    assert [t["complete"] for t in trials] == [True, True]
    total = 0
    for t, steps_late in zip(trials, delayed):
        st = t["steps"]
        flags = {int(j): bool(m) for j, m, f in zip(st["j"], st["miss"], st["final"]) if not f}
        for j in steps_late:
            assert flags[j] and flags[j + 1] and flags[j + 2], j
        assert np.all(np.isfinite(t["X"])) and np.all(np.isfinite(t["U"]))
        total += sum(flags.values())
    assert summarize(log)["deadline_misses"] == total


def test_the_trial_summary_counts_every_missed_step(tmp_path, virtual_bus, monkeypatch):
    N = 200   # T = 0.2 s: late at N - 3, so N - 2 and N - 1 have no answer in time
    res, log, delayed = late_session(tmp_path, virtual_bus, monkeypatch, (N - 3,), trials=1)
    if delayed[0] != [N - 3]:
        pytest.skip(f"no policy call at step {N - 3} (answer late): the host is too loaded")
    (t,) = log.trials()
    st = t["steps"]
    flags = int(np.count_nonzero(st["miss"] & ~st["final"].astype(bool)))
    assert t["summary"]["misses"] == flags


# ---- the refusal rule, without timing -------------------------------------------------------

def test_the_refusal_rule():
    assert not too_many_missed(0, 4000, 0.0)
    assert too_many_missed(1, 4000, 0.0)
    assert not too_many_missed(40, 4000, 0.01) and too_many_missed(41, 4000, 0.01)
    assert not too_many_missed(4000, 4000, 1.0)
    assert WireSettings().max_missed_fraction == 0.01
    with pytest.raises(UserError, match="max_missed_fraction"):
        Config().with_overrides(wire={"max_missed_fraction": 1.5})


def synthetic_trial(N: int, missed: int, start: int = 5) -> TrialData:
    """A real-time trial that stood still at x0 with `missed` steps completed after a miss."""
    rec = RunRecord.allocate(N, 1e-3, "realtime", "encoders", "alpha-beta")
    rec.x[:] = X0
    rec.u[:] = 0.0
    rec.u_policy[:] = 0.0
    rec.compute[:] = 1e-5
    rec.measured[:] = True
    gone = slice(start, start + missed)
    rec.x[gone] = np.nan
    rec.u[gone] = np.nan
    rec.miss[gone] = True
    rec.miss_reason[gone] = MissReason.NO_ANSWER
    rec.steps_done = N - missed
    return TrialData(rec, [], None, time.time_ns(), time.perf_counter(), 0.2)


@pytest.mark.parametrize("missed, refused", [(0, False), (10, False), (11, True), (50, True)])
def test_a_session_refuses_a_trial_over_max_missed_fraction(tmp_path, virtual_bus, monkeypatch,
                                                            missed, refused):
    import harness.session as session

    N = 200
    assert TrialData(synthetic_trial(N, missed).record, [], None, 0, 0.0, 0.0).completed()[2] == missed
    monkeypatch.setattr(session, "run_trial", lambda rig, frames, policy, problem, **kw: synthetic_trial(N, missed))
    cfg = Config().with_overrides(task={"T": N * 1e-3}, method={"max_trials": 1},
                                  wire={"bus": virtual_bus, "max_missed_fraction": 0.05},
                                  output={"dir": str(tmp_path), "name": f"m{missed}"})
    if refused:
        with pytest.raises(UserError, match=f"trial 0: {missed} of {N} steps missed their deadline "
                                            r"\(more than 5.00%, \[wire\] max_missed_fraction\)"):
            Session(cfg, out=quiet).run()
        (t,) = open_log(tmp_path / f"m{missed}.mcap").trials()
        assert t["summary"] is not None and not t["complete"]       # logged, not used
    else:
        res = Session(cfg, out=quiet).run()
        assert len(res.outcomes) == 1 and res.outcomes[0].accepted
        (t,) = open_log(res.path).trials()
        assert t["complete"] and t["summary"]["filled_steps"] == missed
