"""hil replay: a logged trial through the controller again gives the same setpoint frames bit
for bit; a changed controller, or changed inputs, diverge where they should; --onto plays
the controller's frames onto a bus in order."""
import json
import threading

import numpy as np
import pytest

from can_bridge.wire import codec
from harness.log.analyze import open_log
from harness.log.channels import decode_frames, encode_frames, frame_tuples, message_trial
from harness.cli import main
from harness.config import Config
from harness.replay import ScaledPolicy, replay, play_onto
from harness.session import Session
from harness.log.viewer import PROTO, SCHEMAS as VIEWER_SCHEMAS

VIEWER_TOPICS = set(PROTO) | set(VIEWER_SCHEMAS)

UNIT = codec.TORQUE_UNIT


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    base = dict(task={"T": 0.1}, method={"max_trials": 3})
    ok = Session(Config().with_overrides(**base, wire={"bus": "virtual:replay-a"},
                                         output={"dir": str(tmp), "name": "ok"}), out=lambda *_: None).run()
    cfg = Config().with_overrides(**base, wire={"bus": "virtual:replay-b"},
                                  output={"dir": str(tmp), "name": "aborted"})
    try:
        Session(cfg.with_faults("status:encoder2,trials=1,steps=60,cof=true"), out=lambda *_: None).run()
    except Exception:
        pass
    return ok.path, tmp / "aborted.mcap"


@pytest.mark.parametrize("trial", [0, 1, 2])
def test_every_trial_replays_bit_for_bit(logs, trial):
    r = replay(logs[0], trial)
    assert r.identical and r.divergence is None and r.reference_error == 0.0, r.report()
    assert r.frames == 3 * 100 + 3       # every setpoint, and the three that end the run


def test_a_perturbed_gain_diverges_at_the_first_setpoint_it_changes(logs):
    r = replay(logs[0], 1, wrap=lambda p: ScaledPolicy(p, 1.01))
    assert not r.identical
    # independently, from the log: the policy's outputs of trial 1 and where 1 % first moves
    # a torque by a whole per mille (the controller's inputs are equal up to there)
    log = open_log(logs[0])
    steps = log.trials()[1]["steps"]
    u = np.array([steps[j]["u"] for j in range(100)])
    moved = np.round(np.clip(u * 1.01, -0.2, 0.2) / UNIT) != np.round(np.clip(u, -0.2, 0.2) / UNIT)
    j, k = np.argwhere(moved)[0]
    assert (r.divergence.step, r.divergence.index) == (j, 3 * j + k)
    assert r.divergence.logged[0] == r.divergence.replayed[0] == 0x201 + k
    assert "first divergence at step" in r.report()


def test_an_aborted_trial_replays_to_the_same_abort(logs):
    r = replay(logs[1])
    assert r.trial == 1 and r.identical
    assert r.abort == r.logged_abort and r.abort.startswith("SYNC 60: encoder 2 reading invalid")


def test_changed_inputs_diverge_where_they_were_changed(logs, tmp_path):
    """The replay feeds the logged frames: move one encoder reading of the log by 100 counts
    and the setpoint answering it changes."""
    from harness.log.writer import McapLog
    log = open_log(logs[0])
    out = McapLog(tmp_path / "moved.mcap", log.metadata["config"]["toml"], {"k": "v"})
    syncs = -1
    for topic, t, raw in log.raw_records():
        if topic == "/can/frames" and message_trial("CanFrames", raw) == 2:   # one SYNC cycle
            frames = frame_tuples(decode_frames([raw]))
            if frames[0][1] == "tx" and frames[0][2] == codec.SYNC_ID:
                syncs += 1
            if syncs == 40:
                for i, f in enumerate(frames):
                    if f[1] == "rx" and f[2] == 0x191:
                        e = codec.decode_encoder(f[6])
                        data = codec.encode_encoder(codec.ssi_word((e.angle + 100) % 4096), e.counter)
                        frames[i] = f[:6] + (data,) + f[7:]
                [(t, raw)] = encode_frames(2, frames)
        if topic in VIEWER_TOPICS:      # the copy is written without the 3D viewer's channels
            continue
        out.put_raw(topic, t, raw)
    out.close()
    r = replay(tmp_path / "moved.mcap", 2)
    assert not r.identical and r.divergence.step == 40


def test_the_command(logs, capsys):
    assert main(["replay", str(logs[0]), "--trial", "2"]) == 0
    assert "identical, bit for bit" in capsys.readouterr().out
    assert main(["replay", str(logs[0]), "--trial", "1", "--perturb", "1.01"]) == 1
    assert "first divergence at step" in capsys.readouterr().out
    assert main(["replay", str(logs[0]), "--trial", "9"]) == 2


def test_onto_a_bus_plays_the_controllers_frames_in_order(logs, virtual_bus):
    from can_bridge.wire.bus import open_bus
    listener = open_bus(virtual_bus)
    got, stop = [], threading.Event()

    def rx():
        while not stop.is_set():
            m = listener.recv(0.02)
            if m is not None:
                got.append((m.arbitration_id, bytes(m.data)))

    th = threading.Thread(target=rx)
    th.start()
    try:
        r = play_onto(logs[0], virtual_bus, trial=1, hot=True, period=2e-4)
        r_all = play_onto(logs[0], virtual_bus, trial=0)
    finally:
        import time
        time.sleep(0.1)
        stop.set()
        th.join()
        listener.shutdown()
    log = open_log(logs[0])
    frames = sorted(log.topic("/can/frame"), key=lambda tm: tm[0])
    hot = [(m["id"], bytes(m["data"])) for _, m in frames if m["trial"] == 1 and m["dir"] == "tx"
           and m["id"] in (0x080, 0x201, 0x202, 0x203)]
    every = [(m["id"], bytes(m["data"])) for _, m in frames if m["trial"] == 0 and m["dir"] == "tx"]
    assert got == hot + every
    assert r["syncs"] == 101 and r["duration_s"] >= 100 * 2e-4        # paced: never faster
    assert r_all["frames"] == len(every)
