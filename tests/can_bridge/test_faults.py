"""Faults as configuration (can_bridge.faults): each kind is injected exactly as specified,
judged against independent truth — what the controller's frame tap saw (what the log
records), the stand-in's own counters, the FMU's ground truth — never against the layer's
own bookkeeping alone."""
import dataclasses
import json
import math

import numpy as np
import pytest

from can_bridge.faults import (FaultyPort, KINDS, RigFaults, Recorder, Active, parse_fault,
                               parse_faults)
from can_bridge.rig import PlantProcess, open_rig, rig_for
from can_bridge.wire import codec
from harness.config import Config, from_dict, load_config
from harness.log.channels import frame_tuples
from harness.trial import FrameBuffer
from plants.errors import UserError

N = 100          # steps per run
UNIT = codec.TORQUE_UNIT


def u_of(j):
    """A policy output with a different, known torque per drive (well inside the box)."""
    return np.array([0.01 * math.sin(j / 7), -0.012 * math.cos(j / 11), 0.008 * math.sin(j / 5) + 0.002])


def policy(j, x):
    return u_of(j)


# ---------------------------------------------------------------------------- the spec

def test_compact_and_table_forms_are_one_spec_and_round_trip():
    f = parse_fault("drop:rpdo1,every=10,steps=50-99,trials=1-")
    assert (f.kind, f.target, f.trials, f.steps, f.param("every")) == ("drop", "rpdo1", (1, None), (50, 99), 10)
    assert parse_fault(f.as_dict()) == f and parse_fault(f.compact()) == f
    g = parse_fault({"kind": "status", "target": "encoder1", "time": [0.05, 0.1], "ocf": False})
    assert g.step_window(1e-3) == (50, 100) and g.param("ocf") is False
    assert parse_fault("sync_loss").target == "sync"          # default targets
    assert parse_fault("emcy:drive2,code=0x2310").param("code") == 0x2310


@pytest.mark.parametrize("text, message", [
    ("dropp:rpdo1", "kind 'dropp': expected one of drop"),
    ("drop", "(drop): a target is needed"),
    ("drop:rpdo9", "target 'rpdo9'"),
    ("drop:0x600", "target 0x600: not a hot-path frame"),
    ("drop:rpdo1,pp=3", "unknown parameter 'pp'"),
    ("drop:rpdo1,p=1.5", "p: expected a number <= 1.0"),
    ("drop:rpdo1,steps=5-3", "steps: empty range"),
    ("drop:rpdo1,steps=1,time=0.1", "give steps or time, not both"),
    ("bias:encoder1", "needs counts or rad"),
    ("param:plant,name=m_ee", "needs scale or value"),
    ("param:plant,name=zz,scale=2", "name: expected an arm parameter"),
    ("delay:rpdo,periods=0", "periods: expected a number >= 1"),
    ("gain:drive4,gain=2", "target 'drive4'"),
    ("drop:rpdo1,every", "'every' is not key=value"),
])
def test_a_bad_fault_is_one_line_naming_it(text, message):
    with pytest.raises(UserError) as e:
        parse_fault(text)
    assert message in str(e.value) and "\n" not in str(e.value)
    assert str(e.value).startswith(f"--fault {text!r}")


def test_every_kind_has_a_layer_and_a_usable_default():
    for name, k in KINDS.items():
        assert k.layer in ("wire", "encoder", "drive", "plant", "host")
        spec = {"kind": name, "target": k.default_target or "rpdo1"}
        spec.update({"sync_jitter": {"max": 0.01}, "status": {"ocf": False}, "bias": {"counts": 1},
                     "noise": {"std": 0.01}, "resolution": {"bits": 8}, "saturation": {"limit": 0.1},
                     "gain": {"gain": 1.1}, "rogue": {"torque": 0.01},
                     "param": {"name": "m_ee", "scale": 1.2}, "overrun": {"ms": 1}}.get(name, {}))
        assert parse_fault(spec).layer == k.layer


def test_the_selector_every_count_and_p():
    a = Active(parse_fault("drop:rpdo1,steps=10-39,every=5,count=3"), 1e-3)
    a.new_trial(0)
    assert [j for j in range(100) if a.fires(0, j)] == [14, 19, 24]
    assert not Active(parse_fault("drop:rpdo1,trials=2"), 1e-3).fires(1, 0)
    # p: a stream of its own per (seed, fault, trial): the same trial gives the same losses
    picks = []
    for seed in (0, 0, 1):
        a = Active(parse_fault(f"drop:rpdo1,p=0.3,seed={seed}"), 1e-3)
        a.new_trial(4)
        picks.append([j for j in range(200) if a.fires(4, j)])
    assert picks[0] == picks[1] != picks[2]
    assert 30 < len(picks[0]) < 90


def test_faults_in_the_session_toml_and_on_the_command_line():
    cfg = Config().with_faults("drop:rpdo1,every=10,steps=50-99", "param:plant,name=m_ee,scale=1.2,trials=10-")
    import tomllib
    again = from_dict(tomllib.loads(cfg.to_toml()))
    assert again.faults == cfg.faults and "[[faults]]" in cfg.to_toml()
    assert again.with_overrides(task={"T": 0.3}).faults == cfg.faults
    assert again.rig_spec().faults == cfg.faults
    with pytest.raises(UserError, match=r"^config faults\[0\] \(drop\): a target is needed"):
        from_dict({"faults": [{"kind": "drop"}]})
    with pytest.raises(UserError, match=r"expected an array of tables"):
        from_dict({"faults": {"kind": "drop"}})

    class Args:
        fault = ["rogue:drive2,torque=0.05,trials=1"]
    assert load_config(Args()).faults[0].kind == "rogue"


def test_faults_travel_to_a_plant_process_as_json():
    specs = parse_faults(["drop:rpdo1,p=0.1", "overrun:controller,ms=2"])
    pp = rig_for("socketcan:vcan0", faults=specs, first_trial=3).plant_process("socketcan:vcan0", False, "/x.jsonl")
    back = PlantProcess.from_json(pp.to_json())
    assert back == pp and back.first_trial == 3 and back.fault_log == "/x.jsonl"
    assert parse_faults(back.faults) == specs         # the indices stay those of the whole list
    only_host = rig_for("socketcan:vcan0", faults=parse_faults(["overrun:controller,ms=2"]))
    assert only_host.plant_process("socketcan:vcan0", False).faults == ()   # no layer in the child


def test_a_childs_records_are_read_whole_lines_only(tmp_path):
    path = tmp_path / "f.jsonl"
    rec = Recorder(str(path))
    rec({"t_ns": 2, "trial": 0, "kind": "drop"})
    rec({"t_ns": 1, "trial": 0, "kind": "drop"})
    with open(path, "a") as fh:
        fh.write('{"t_ns": 3, "tri')               # the child is writing this one
    rf = RigFaults([], 1e-3, log_path=str(path))
    assert [r["t_ns"] for r in rf.take()] == [1, 2]
    with open(path, "a") as fh:
        fh.write('al": 1}\n')
    assert [r["t_ns"] for r in rf.take()] == [3]
    rf.close()
    assert not path.exists()


def test_the_rig_refuses_faults_it_cannot_inject():
    from can_bridge.faults import check_rig
    with pytest.raises(UserError, match=r"faults\[0\] \(error_frame\): simulated on the virtual bus only"):
        check_rig(parse_faults(["error_frame:encoder1"]), virtual=False, stand_in=True)
    with pytest.raises(UserError, match=r"faults\[0\] \(bias\): acts in the stand-in plant"):
        check_rig(parse_faults(["bias:encoder1,counts=1"]), virtual=False, stand_in=False)
    check_rig(parse_faults(["overrun:controller,ms=1"]), virtual=False, stand_in=False)


def test_no_fault_installs_nothing_on_the_hot_path(virtual_bus):
    with open_rig(rig_for(virtual_bus)) as rig:
        assert rig.faults is None and rig.plant.faults is None
        assert type(rig.plant.port).__name__ == "VirtualPort"
        assert rig.plant.encoders.hook is None and rig.plant.drive_hook is None
    with open_rig(rig_for(virtual_bus + "b", faults=parse_faults(["drop:rpdo1,trials=99"]))) as rig:
        assert isinstance(rig.plant.port, FaultyPort) and rig.faults.layer is rig.plant.faults


# ---------------------------------------------------------------------------- on a rig

class Run:
    def __init__(self, rig, frames):
        self.rig, self.frames = rig, frames
        self.plant = rig.plant

    def __call__(self, n=N):
        rig = self.rig
        rig.ctl.reset_plant(rig.spec.x0)
        rig.truth.take()
        self.frames.take()
        before = self.plant.snapshot_stats()
        rec = rig.ctl.run(policy, n, x0_hint=rig.spec.x0)
        truth = rig.truth.take()
        after = self.plant.snapshot_stats()
        missed = [a - b for a, b in zip(after["missed_setpoints"], before["missed_setpoints"])]
        inj = rig.faults.take()
        return rec, frame_tuples(self.frames.take()), truth, missed, inj


def rx(frames, fid=None):
    return [f for f in frames if f[1] == "rx" and (fid is None or f[2] == fid)]


def tx(frames, fid=None):
    return [f for f in frames if f[1] == "tx" and (fid is None or f[2] == fid)]


def steps_of(frames):
    """Each frame with the step it belongs to (the SYNCs sent before it - 1)."""
    j, out = -1, []
    for f in frames:
        if f[1] == "tx" and f[2] == codec.SYNC_ID:
            j += 1
        out.append((j, f))
    return out


NON_FATAL = [
    "drop:rpdo2,trials=0,steps=10-79,every=7",                   # 0
    "duplicate:tpdo3,trials=1,steps=20-29",                      # 1
    "duplicate:encoder2,trials=1,steps=40-44,copies=2",          # 2
    "delay:rpdo,trials=2,periods=1",                             # 3
    "reorder:encoder1,trials=3,steps=30",                        # 4
    "reorder:rpdo3,trials=3,steps=40",                           # 5
    "corrupt:tpdo1,trials=3,steps=60,bit=16",                    # 6
    "error_frame:tpdo2,trials=4,steps=5-6,n=3",                  # 7
    "sync_jitter:sync,trials=4,steps=70,min=0.02,max=0.02",      # 8
    "bias:encoder1,trials=5,steps=0-9,counts=5",                 # 9
    "resolution:encoder2,trials=5,steps=10-19,bits=8",           # 10
    "status:encoder3,trials=5,steps=20-29,mag_inc=true",         # 11
    "noise:encoder1,trials=5,steps=50-59,std=0.01",              # 12
    "gain:drive1,trials=6,gain=1.5",                             # 13
    "dead_time:drive3,trials=6,periods=2",                       # 14
    "param:plant,trials=6,name=m_ee,scale=1.2",                  # 15
]
FATAL = [
    "status:encoder1,trials=7,steps=30,ocf=false",               # 16
    "parity:encoder2,trials=8,steps=31",                         # 17
    "stale:encoder3,trials=9,steps=32",                          # 18
    "corrupt:encoder1,trials=10,steps=33,dlc=3",                 # 19
    "emcy:drive2,trials=11,steps=34,code=0x2310",                # 20
    "fault_bit:drive3,trials=12,steps=35",                       # 21
    "rogue:drive1,trials=13,steps=36,torque=0.03",               # 22
    "saturation:drive2,trials=14,limit=0.001",                   # 23
    "sync_loss:sync,trials=15,steps=37-",                        # 24
    "bus_off:plant,trials=16,steps=38-40",                       # 25
    "kill:plant,trials=17,steps=39",                             # 26
]


@pytest.fixture(scope="module")
def runs():
    """Every kind on one rig, each in a trial of its own (a trial = a bench reset + a run)."""
    import os
    frames = FrameBuffer()
    # a step deadline well beyond the injected 20 ms SYNC delay, whatever the host does
    spec = rig_for(f"virtual:test-faults-{os.getpid()}", faults=parse_faults(NON_FATAL + FATAL), truth=True,
                   wire={"measure_timeout": 0.3})
    rig = open_rig(spec, on_frame=frames)
    run = Run(rig, frames)
    try:
        yield [run() for _ in range(18)], rig
    finally:
        rig.close()


def test_drop_every_kth_setpoint_in_a_step_window(runs):
    (rec, fr, truth, missed, inj), _ = runs[0][0], runs[1]
    assert [r["step"] for r in inj] == list(range(16, 80, 7)) and {r["id"] for r in inj} == {0x202}
    assert len(tx(fr, 0x202)) == N + 2           # it sent every one (+ the opening frame, the disable)
    assert missed == [0, 10, 0]                  # the drive missed exactly the 10 dropped ones
    assert not rec.aborted


def test_duplicates_reach_the_controller_as_extra_frames(runs):
    rec, fr, truth, missed, inj = runs[0][1]
    assert len(rx(fr, 0x183)) == N + 1 + 10 and len(rx(fr, 0x192)) == N + 1 + 2 * 5
    # a copy comes right behind its original (the stand-in answers in arbitration order):
    # counted, never used twice
    assert rec.frames_rx["duplicate"] == 10 + 2 * 5 and rec.frames_rx["stale"] == 0
    assert rec.frames_rx["tpdo"] == 3 * (N + 1) + 10
    assert rec.frames_rx["encoder"] == 3 * (N + 1) + 10
    assert sorted(r["step"] for r in inj if r["id"] == 0x183) == list(range(20, 30))


def test_a_one_period_delay_makes_each_setpoint_act_one_period_late(runs):
    rec, fr, truth, missed, inj = runs[0][2]
    assert not rec.aborted and len(inj) == 3 * (N + 1)
    tau = truth["tau"]                           # the FMU's input over the period ending at SYNC k
    assert np.allclose(tau[1], 0.0)
    np.testing.assert_allclose(tau[2:N + 1], rec.u[0:N - 1], atol=1e-12)   # u_{k-2}, not u_{k-1}


def test_reorder_and_a_bit_flip(runs):
    rec, fr, truth, missed, inj = runs[0][3]
    at = steps_of(fr)
    enc30 = [f[2] for j, f in at if j == 30 and f[1] == "rx" and f[2] in codec.ENCODER_IDS]
    assert enc30 == [0x192, 0x191, 0x193]
    assert missed == [0, 0, 1]                   # RPDO3 of step 40 came after SYNC 41
    tpdo60 = [f for j, f in at if j == 60 and f[1] == "rx" and f[2] == 0x181][0]
    sw, ta = codec.decode_tpdo(tpdo60[6])
    applied = int(round(truth["tau"][60][0] / UNIT))   # what the drive really applied
    assert ta == applied ^ 1 and not rec.aborted  # bit 16 = the LSB of torque actual


def test_error_frames_and_a_late_sync(runs):
    rec, fr, truth, missed, inj = runs[0][4]
    errs = [f for f in rx(fr) if f[7]]
    assert len(errs) == 6 and {f[2] for f in errs} == {0x182} and rec.frames_rx["error_frames"] == 6
    at = steps_of(fr)
    # from the setpoint stamped before SYNC 70 left (the SYNC's own stamp may come after
    # the plant has it) to the first frame of the answer: the injected 20 ms, at least
    t_before = [f[0] for j, f in at if j == 69 and f[1] == "tx" and f[2] in codec.DRIVE_RPDO_IDS][-1]
    answer = codec.ENCODER_IDS + codec.DRIVE_TPDO_IDS
    t_ans = [f[0] for j, f in at if j == 70 and f[1] == "rx" and f[2] in answer][0]
    assert t_ans - t_before >= 20e6
    assert not rec.aborted


def test_encoder_faults_against_the_true_angle(runs):
    rec, fr, truth, missed, inj = runs[0][5]
    q = truth["x"][:, :3]
    counts = np.array([[codec.angle_to_counts(v) for v in row] for row in q])
    raw = rec.enc_raw
    assert np.array_equal(raw[0:10, 0], (counts[0:10, 0] + 5) % 4096)
    assert np.array_equal(raw[10:50, 0], counts[10:50, 0])
    assert np.array_equal(raw[10:20, 1], counts[10:20, 1] >> 4 << 4)
    assert np.array_equal(raw[20:, 1], counts[20:, 1])
    assert np.all(rec.enc_status[20:30, 2] & codec.MAG_INC) and not np.any(rec.enc_status[30:, 2] & codec.MAG_INC)
    assert np.all(rec.enc_valid[:N + 1])          # MagINC is recorded, not judged
    noise = {r["step"]: r["value"] for r in inj if r["kind"] == "noise"}
    assert sorted(noise) == list(range(50, 60))
    assert np.array_equal(raw[50:60, 0], (counts[50:60, 0] + [noise[j] for j in range(50, 60)]) % 4096)
    assert any(noise.values())


def test_drive_faults_against_the_fmus_input(runs):
    (rec, fr, truth, missed, inj), rig = runs[0][6], runs[1]
    tau, u = truth["tau"], rec.u
    p = np.round(u[:, 0] / UNIT)                  # the per mille drive 1 was sent
    np.testing.assert_allclose(tau[1:N + 1, 0], np.round(p * 1.5) * UNIT, atol=1e-12)
    np.testing.assert_allclose(tau[1:N + 1, 1], u[0:N, 1], atol=1e-12)     # drive 2 untouched
    np.testing.assert_allclose(tau[3:N + 1, 2], u[0:N - 2, 2], atol=1e-12) # 2 periods more
    assert np.allclose(tau[1:3, 2], 0.0)
    # the drives report what they were told (report = commanded): no rogue-torque abort
    assert not rec.aborted
    assert [r for r in inj if r["kind"] == "param"][0]["value"] == pytest.approx(0.115 * 1.2)


def test_fatal_faults_abort_at_their_step(runs):
    (results, rig) = runs
    reasons = {k: results[k][0].abort_reason for k in range(7, 18)}
    assert reasons[7].startswith("SYNC 30: encoder 1 reading invalid")
    assert reasons[8].startswith("SYNC 31: encoder 2 reading invalid")
    assert reasons[9].startswith("SYNC 32: encoder 3 reading lost") and results[9][0].frames_rx["stale"] == 1
    assert reasons[10].startswith("SYNC 33: encoder 1 reading lost") and results[10][0].frames_rx["bad_length"] == 1
    assert reasons[11].startswith("SYNC 34: drive 2 in Fault")
    emcy = [f for f in rx(results[11][1], 0x082)]
    assert [codec.decode_emcy(f[6])[0] for f in emcy] == [0x2310]
    assert reasons[12].startswith("SYNC 35: drive 3 in Fault") and not rx(results[12][1], 0x083)
    assert reasons[13].startswith("SYNC 36: drive 1 applies 300 per mille")
    k = int(reasons[14].split(":")[0].split()[1])      # the first step whose command exceeds 0.001
    assert "drive 2" in reasons[14] and abs(results[14][2]["tau"][k][1]) == pytest.approx(0.001)
    for trial, step in ((15, 37), (16, 38), (17, 39)):
        assert reasons[trial].startswith(f"SYNC {step}: no complete answer")
        at = steps_of(results[trial][1])
        assert not [f for j, f in at if j == step and f[1] == "rx" and f[2] in codec.ENCODER_IDS]
    assert {r["action"] for r in results[16][4]} == {"bus_off"}
    assert [r["step"] for r in results[17][4]] == [39]
    t = rig.plant._thread
    if t is not None:
        t.join(1.0)
    assert t is None or not t.is_alive()          # the plant's loop is dead
    for k in range(7, 18):
        assert [r["trial"] for r in results[k][4]] and {r["trial"] for r in results[k][4]} == {k}


def test_a_session_logs_every_injection(tmp_path, virtual_bus):
    """/fault/injected in the log: one message per injection, valid against its schema; the
    log's frames and compute times show the faults."""
    jsonschema = pytest.importorskip("jsonschema")
    from harness.log.analyze import open_log
    from harness.log.writer import SCHEMAS
    from harness.session import Session

    cfg = Config().with_overrides(task={"T": 0.1}, method={"max_trials": 2}, wire={"bus": virtual_bus},
                                  output={"dir": str(tmp_path), "name": "f"})
    cfg = cfg.with_faults("duplicate:tpdo1,trials=1,steps=20-29", "overrun:controller,ms=3,trials=1,steps=10-12")
    res = Session(cfg, out=lambda *_: None).run()
    log = open_log(res.path)
    inj = [m for _, m in log.topic("/fault/injected")]
    v = jsonschema.Draft202012Validator(SCHEMAS["/fault/injected"])
    for m in inj:
        v.validate(m)
    assert sorted((m["fault"], m["step"]) for m in inj) == [(0, j) for j in range(20, 30)] + [(1, 10), (1, 11), (1, 12)]
    assert {m["trial"] for m in inj} == {1}
    frames = [m for _, m in log.topic("/can/frame") if m["trial"] == 1 and m["dir"] == "rx" and m["id"] == 0x181]
    assert len(frames) == 101 + 10
    steps = log.trials()[1]["steps"]
    assert all(steps[j]["compute_us"] >= 3000 for j in (10, 11, 12))   # the injected 3 ms, at least
    assert json.loads(json.dumps(inj)) == inj


@pytest.mark.vcan
def test_faults_in_a_plant_child_process_over_vcan(tmp_path, vcan_channel):
    """The plant as its own process: its faults arrive in its JSON spec, its records come
    back through a file; a kill is a SIGKILL of that process."""
    from harness.log.analyze import open_log
    from harness.session import Session

    cfg = Config().with_overrides(task={"T": 0.1}, method={"max_trials": 2},
                                  wire={"bus": f"socketcan:{vcan_channel}"},
                                  output={"dir": str(tmp_path), "name": "v"})
    cfg = cfg.with_faults("duplicate:tpdo3,trials=1,steps=20-29", "drop:rpdo2,every=7,trials=1,steps=10-79")
    res = Session(cfg, out=lambda *_: None).run()
    log = open_log(res.path)
    inj = [m for _, m in log.topic("/fault/injected")]
    assert sorted(m["step"] for m in inj if m["fault"] == 1) == list(range(16, 80, 7))
    assert sorted(m["step"] for m in inj if m["fault"] == 0) == list(range(20, 30))
    rx3 = [m for _, m in log.topic("/can/frame") if m["trial"] == 1 and m["dir"] == "rx" and m["id"] == 0x183]
    assert len(rx3) == 101 + 10

    killed = cfg.with_overrides(output={"name": "k"}, method={"max_trials": 3})
    killed = dataclasses.replace(killed, faults=()).with_faults("kill:plant,trials=1,steps=40")
    with pytest.raises(UserError, match="trial 1: SYNC 40: no complete answer"):
        Session(killed, out=lambda *_: None).run()
    inj = [m for _, m in open_log(tmp_path / "k.mcap").topic("/fault/injected")]
    assert [(m["trial"], m["step"], m["detail"]) for m in inj] == [(1, 40, "plant process SIGKILLed")]


def test_a_resumed_session_counts_fault_trials_from_the_logs_first(tmp_path, virtual_bus):
    from harness.log.analyze import open_log
    from harness.session import Session

    cfg = Config().with_overrides(task={"T": 0.1}, method={"max_trials": 2}, wire={"bus": virtual_bus},
                                  output={"dir": str(tmp_path), "name": "r"})
    cfg = cfg.with_faults("duplicate:tpdo3,trials=2,steps=5-7")
    part = Session(cfg, out=lambda *_: None).run()
    assert not open_log(part.path).topic("/fault/injected")          # trial 2 never came
    res = Session.resume(part.path, out=lambda *_: None, max_trials=3).run()
    inj = [(m["trial"], m["step"]) for _, m in open_log(res.path).topic("/fault/injected")]
    assert inj == [(2, 5), (2, 6), (2, 7)]


# ---------------------------------------------------------------------------- a new kind

@pytest.fixture
def mirror_kind():
    """A kind that is not in the repository: one class, registered; nothing else edited."""
    from can_bridge.faults.kinds import AngleKind
    from can_bridge.faults.spec import register

    @register
    class Mirror(AngleKind):
        name, doc = "mirror", "the angle read the other way round"

        def angle(self, a, angle):
            return -angle

    yield Mirror
    del KINDS["mirror"]


def test_a_new_kind_is_one_class(mirror_kind, virtual_bus):
    spec = rig_for(virtual_bus, faults=parse_faults(["mirror:encoder2,steps=0-9"]), truth=True)
    frames = FrameBuffer()
    with open_rig(spec, on_frame=frames) as rig:
        rec, _, truth, _, inj = Run(rig, frames)(20)
    counts = np.array([codec.angle_to_counts(v) for v in truth["x"][:, 1]])
    assert np.array_equal(rec.enc_raw[0:10, 1], (-counts[0:10]) % 4096)
    assert np.array_equal(rec.enc_raw[10:20, 1], counts[10:20])
    assert [r["step"] for r in inj if r["kind"] == "mirror"] == list(range(10))
