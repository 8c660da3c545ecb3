"""Reading a session log back (harness.log.analyze.open_log) from a file cut at any byte:
every trial wholly before the cut is complete, none after it, the metadata is there once
the header records are, and every message decodes with its channel's own schema (protobuf
from the stored FileDescriptorSet, or JSON Schema).

The truth is independent of the reader under test: the file size after each trial's
flush (what the writer had put on disk), and the chunk offsets of mcap's own summary
section of the complete file.
"""
from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest

from harness.log.analyze import open_log
from harness.log.writer import McapLog, stamp

CONFIG = "[task]\nT = 0.02\n[method]\nname = 'hiloc'\n"
T0 = 1_700_000_000_000_000_000
N = 12
PER_TRIAL = 1 + 2 * (N + 1) + 1            # one frame batch (no SYNC in it), steps, truth, summary
PER_CHUNK = [1 + PER_TRIAL] + [PER_TRIAL] * 5 + [1]   # + the start event; the finish event


def bundle(k: int, nan: bool = False) -> dict:
    """A trial's arrays shaped like session._log_trial's bundle."""
    rng = np.random.default_rng(k)
    t0 = T0 + k * 10**9
    x = rng.standard_normal((N + 1, 6))
    u_policy = rng.standard_normal((N, 3))
    compute = rng.uniform(1e-5, 1e-4, N)
    if nan:                              # a missed step (real time) / an aborted trial
        x[3] = np.nan
        u_policy[3] = np.nan
        compute[3] = np.nan
    q = rng.standard_normal((N + 1, 3))
    return {"trial": k, "t0_ns": t0, "t0_perf": 100.0,
            "frames": [(t0 + i * 10**6, "rx" if i % 3 else "tx", 0x181 + i % 3, False, False, 4,
                        bytes([i % 256, 1, 2, 3]), i == 5) for i in range(3 * N)],
            "x": x, "x_ref": x + 0.01, "u": u_policy, "u_sent": np.nan_to_num(u_policy),
            "du": rng.standard_normal((N, 3)), "compute": compute, "slack": 1e-3 - compute,
            "miss": np.arange(N) == 3, "t_meas": 100.0 + np.arange(N + 1) * 1e-3,
            "enc_raw": rng.integers(0, 4096, (N + 1, 3)), "enc_valid": np.ones((N + 1, 3), bool),
            "truth": {"q": q, "qd": q * 2, "x_E": q[:, 0], "y_E": q[:, 1],
                      "t": 100.0 + np.arange(N + 1) * 1e-3}}


def summary(k: int, aborted: bool = False) -> dict:
    nan = float("nan")
    return {"timestamp": stamp(T0 + k * 10**9 + N * 10**6), "trial": k, "method": "hiloc",
            "cost": nan if aborted else 2.0 - 0.1 * k, "cost_true": nan if aborted else 2.0 - 0.1 * k,
            "alpha": nan if aborted else 0.5, "accepted": not aborted, "du_sum": 1.0,
            "cost_change": nan, "sweep_ms": 10.0, "steps": N, "wall_s": 0.05, "aborted": aborted,
            "abort_reason": "drive 2 fault" if aborted else "", "misses": 1, "filled_steps": 0,
            "compute_p50_us": 50.0, "compute_p99_us": 99.0, "compute_max_us": 100.0,
            "frames_tx": {"sync": N + 1, "rpdo": 3 * N, "total": 4 * N + 1},
            "frames_rx": {"tpdo": 3 * N, "total": 6 * N}, "done": k == 5, "reason": "budget"}


def event(t: int, kind: str) -> tuple:
    return "/session/event", t, {"timestamp": stamp(t), "kind": kind, "text": f"{kind} text"}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """Six trials flushed one by one; the sizes on disk after the constructor and each flush."""
    path = tmp_path_factory.mktemp("rec") / "six.mcap"
    log = McapLog(path, CONFIG, {"method": "hiloc", "started": "today"}, b"<fmiModelDescription/>")
    meta_end = path.stat().st_size
    log.put(*event(T0 - 1, "start"))
    flushed, puts = [], []
    for k in range(6):
        log.put_trial(bundle(k))
        log.put("/trial/summary", T0 + k * 10**9 + N * 10**6, summary(k))
        log.flush()
        flushed.append(path.stat().st_size)
    log.put(*event(T0 + 10**10, "finish"))
    log.close()
    full = path.read_bytes()
    from mcap.reader import make_reader   # mcap's own index of the complete file
    with open(path, "rb") as fh:
        chunks = sorted((c.chunk_start_offset, c.chunk_start_offset + c.chunk_length)
                        for c in make_reader(fh).get_summary().chunk_indexes)
    # the end of the last chunk written by each flush (its message index follows it)
    data_end = [max(e for s, e in chunks if s < f) for f in flushed]
    return {"path": path, "bytes": full, "meta_end": meta_end, "flushed": flushed,
            "data_end": data_end, "chunks": chunks, "whole": open_log(path),
            "raw": list(open_log(path).raw_records())}


def cut_at(written, tmp_path, c):
    p = tmp_path / f"cut{c}.mcap"
    p.write_bytes(written["bytes"][:c])
    return open_log(p)


def test_the_whole_file_reads_complete(written):
    log = written["whole"]
    assert not log.truncated and log.recovered.endswith("; complete")
    assert [t["trial"] for t in log.trials() if t["complete"]] == list(range(6))
    assert [m["kind"] for _, m in log.topic("/session/event")] == ["start", "finish"]
    # one chunk per trial (small trials): the first also holds the start event, then the
    # finish event's chunk
    assert len(written["chunks"]) == 7
    assert all(d <= f for d, f in zip(written["data_end"], written["flushed"]))
    assert written["meta_end"] <= written["chunks"][0][0]   # the first chunk right after them


def test_cuts_anywhere_recover_exactly_the_trials_before_the_cut(written, tmp_path):
    size = len(written["bytes"])
    whole = written["whole"]
    rng = random.Random(20240611)
    cuts = sorted(rng.sample(range(written["meta_end"], size), 20))
    for f, d in zip(written["flushed"], written["data_end"]):     # and the edges
        cuts += [d - 1, d, f - 1, f]
    cuts += [written["meta_end"], size - 9, size - 1]
    for c in cuts:
        log = cut_at(written, tmp_path, c)
        expected = [k for k, d in enumerate(written["data_end"]) if d <= c]
        got = [t["trial"] for t in log.trials() if t["complete"]]
        assert got == expected, (c, log.recovered)
        # a trial that was wholly flushed (file size after its flush) is always in
        assert {k for k, f in enumerate(written["flushed"]) if f <= c} <= set(got)
        # every message of every whole chunk before the cut, in file order, nothing else
        raw = list(log.raw_records())
        assert len(raw) == sum(n for n, (_, e) in zip(PER_CHUNK, written["chunks"]) if e <= c)
        assert raw == written["raw"][: len(raw)]
        assert log.metadata == whole.metadata and log.attachments == whole.attachments
        assert log.truncated and log.recovered.startswith("read "), log.recovered
        assert f" of {c} bytes" in log.recovered


def test_the_metadata_is_readable_from_every_cut_after_it(written, tmp_path):
    m = written["meta_end"]
    for c in range(m, m + 200, 7):
        log = cut_at(written, tmp_path, c)
        assert log.metadata["config"] == {"toml": CONFIG}, (c, log.recovered)
        assert set(log.attachments) == {"config.toml", "modelDescription.xml"}
    for c in (5, 8, 20, 60, m - 1):          # inside the header records: no crash, no data
        log = cut_at(written, tmp_path, c)
        assert log.truncated and log.trials() == [] and list(log.raw_records()) == [], log.recovered


def test_every_byte_around_a_chunk_boundary(written, tmp_path):
    """Exhaustive around the end of trial 2's chunk and the end of its message index."""
    d2, f2 = written["data_end"][2], written["flushed"][2]
    for c in [*range(d2 - 40, d2 + 40), *range(f2 - 40, f2 + 40)]:
        log = cut_at(written, tmp_path, c)
        got = [t["trial"] for t in log.trials() if t["complete"]]
        assert got == ([0, 1, 2] if c >= d2 else [0, 1]), (c, log.recovered)


def damaged_copy(written, tmp_path, *flips, cut=None):
    """The file with the byte at each offset of `flips` inverted, cut at `cut`."""
    data = bytearray(written["bytes"])
    for o in flips:
        data[o] ^= 0xFF
    p = tmp_path / "bad.mcap"
    p.write_bytes(bytes(data[:cut]))
    return open_log(p)


def test_a_damaged_chunk_is_skipped_and_every_other_trial_recovered(written, tmp_path):
    """One flipped byte in any trial's chunk (its compressed data: zstd or the CRC fails):
    that trial is damaged, every other one complete, and the reading went on to the end."""
    for k in range(6):
        s, e = written["chunks"][k]
        for off in (s + 60, (s + e) // 2, e - 10):
            log = damaged_copy(written, tmp_path, off)
            got = [t["trial"] for t in log.trials() if t["complete"]]
            assert [t["trial"] for t in log.trials() if t["damaged"]] == [k], (k, off, log.recovered)
            assert got == [i for i in range(6) if i != k], (k, off, log.recovered)
            assert len(log.damaged) == 1 and log.damaged[0]["offset"] == s, log.damaged
            assert f"damaged, skipped: {e - s} bytes at byte {s}" in log.recovered, log.recovered
            assert not log.truncated        # the file is whole: damaged, not cut short
            events = [m["kind"] for _, m in log.topic("/session/event")]
            assert events == (["finish"] if k == 0 else ["start", "finish"])


def test_a_damaged_record_header_is_resynchronised(written, tmp_path):
    """A flipped byte in trial 3's chunk length: the record no longer delimits itself; the
    reader finds trial 4's chunk (its fixed fields agree with its length) and goes on."""
    s, _ = written["chunks"][3]
    for off in (s + 1, s + 3, s + 8, s):    # the length's low, middle, high byte; the opcode
        log = damaged_copy(written, tmp_path, off)
        assert [t["trial"] for t in log.trials() if t["complete"]] == [0, 1, 2, 4, 5], (off, log.recovered)
        assert [t["trial"] for t in log.trials() if t["damaged"]] == [3], log.recovered
        # one or two records skipped (a shorter length leaves the rest of the chunk behind),
        # from the chunk's start up to trial 4's chunk, nothing after it
        assert log.damaged[0]["offset"] == s, log.damaged
        assert all(s <= d["offset"] < written["chunks"][4][0] for d in log.damaged), log.damaged


def test_channels_defined_in_a_damaged_first_chunk(written, tmp_path):
    """The first chunk holds the schemas and channels: the later chunks still decode, from
    the summary section of a whole file, or from the writer's channel table (metadata) in a
    file cut before its summary."""
    s, e = written["chunks"][0]
    whole = damaged_copy(written, tmp_path, s + 100)
    cut = damaged_copy(written, tmp_path, s + 100, cut=written["flushed"][5])
    for log in (whole, cut):
        assert [t["trial"] for t in log.trials() if t["complete"]] == [1, 2, 3, 4, 5], log.recovered
        assert [t["trial"] for t in log.trials() if t["damaged"]] == [0]
    assert cut.metadata["channels"]


def test_damaged_and_cut(written, tmp_path):
    """Trial 2 damaged, the file cut inside trial 5's chunk: 0, 1, 3, 4 complete, 2
    damaged, 5 neither (cut, not damaged), and the line says both."""
    s2, e2 = written["chunks"][2]
    s5, e5 = written["chunks"][5]
    log = damaged_copy(written, tmp_path, (s2 + e2) // 2, cut=(s5 + e5) // 2)
    assert [t["trial"] for t in log.trials() if t["complete"]] == [0, 1, 3, 4]
    assert [t["trial"] for t in log.trials() if t["damaged"]] == [2]
    assert log.truncated and "cut inside a chunk record" in log.recovered and "damaged" in log.recovered


def test_not_an_mcap_file(tmp_path):
    from plants.errors import UserError
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world, not mcap")
    with pytest.raises(UserError, match="not an MCAP file"):
        open_log(p)


def test_every_message_decodes_with_its_channels_own_schema(tmp_path):
    """protobuf channels with the protobuf library and the FileDescriptorSet the file
    stores, JSON channels with jsonschema; the decoded values are the bundle's, including
    the non-finite values of a missed step and an aborted trial."""
    import jsonschema
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from google.protobuf.unknown_fields import UnknownFieldSet
    from mcap.stream_reader import StreamReader
    from mcap.records import Channel, Schema, Message

    path = tmp_path / "schema.mcap"
    log = McapLog(path, CONFIG, {"method": "hiloc"}, b"<x/>")
    log.put(*event(T0 - 1, "start"))
    b0 = bundle(0, nan=True)
    log.put_trial(b0)
    log.put("/trial/summary", T0 + N * 10**6, summary(0))
    log.put_trial(bundle(1, nan=True))
    log.put("/trial/summary", T0 + 10**9 + N * 10**6, summary(1, aborted=True))
    log.put_raw("/session/event", T0 + 5, json.dumps({"timestamp": stamp(T0 + 5), "kind": "resume",
                                                        "text": "copied"}).encode())
    log.flush()
    log.put(*event(T0 + 10**10, "finish"))
    log.close()

    schemas, channels, seen, decoders = {}, {}, {}, {}
    decoded: dict = {}
    with open(path, "rb") as fh:        # mcap's own stream reader: what Foxglove would see
        for rec in StreamReader(fh).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = (rec.topic, rec.schema_id, rec.message_encoding)
            elif isinstance(rec, Message):
                topic, sid, enc = channels[rec.channel_id]
                sch = schemas[sid]
                if sid not in decoders:
                    if enc == "protobuf":
                        assert sch.encoding == "protobuf"
                        pool = descriptor_pool.DescriptorPool()
                        for f in descriptor_pb2.FileDescriptorSet.FromString(sch.data).file:
                            pool.Add(f)
                        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(sch.name))
                        decoders[sid] = cls.FromString
                    else:
                        assert enc == "json" and sch.encoding == "jsonschema"
                        js = json.loads(sch.data)
                        v = jsonschema.validators.validator_for(js)
                        v.check_schema(js)
                        validator = v(js)

                        def check(data, validator=validator, topic=topic):
                            msg = json.loads(data)
                            json.dumps(msg, allow_nan=False)    # strict JSON: no NaN literals
                            errors = list(validator.iter_errors(msg))
                            assert not errors, (topic, msg, [e.message for e in errors])
                            return msg
                        decoders[sid] = check
                m = decoders[sid](rec.data)
                if enc == "protobuf":     # nothing the schema does not name
                    assert len(UnknownFieldSet(m)) == 0, topic
                decoded.setdefault(topic, []).append(m)
                seen[topic] = seen.get(topic, 0) + 1
    assert seen == {"/session/event": 3, "/can/frames": 2, "/controller/step": 2 * (N + 1),
                    "/plant/truth": 2 * (N + 1), "/trial/summary": 2}
    # the values, as protobuf decodes them, are the bundle's
    steps = [m for m in decoded["/controller/step"] if m.trial == 0]
    assert [m.j for m in steps] == list(range(N + 1)) and steps[-1].final
    x = np.array([list(m.x) for m in steps])
    assert np.array_equal(x, b0["x"], equal_nan=True)
    assert np.array_equal(np.array([list(m.u_sent) for m in steps[:N]]), b0["u_sent"])
    assert np.allclose(np.array([list(m.dx) for m in steps]), b0["x"] - b0["x_ref"], equal_nan=True)
    assert [list(m.enc_raw) for m in steps] == b0["enc_raw"].tolist()
    assert np.isnan(steps[3].compute_us) and steps[3].miss and not steps[2].miss
    fr = decoded["/can/frames"][0]
    assert fr.trial == 0 and list(fr.t_ns) == [f[0] for f in b0["frames"]]
    assert list(fr.id) == [f[2] for f in b0["frames"]] and list(fr.dlc) == [4] * (3 * N)
    assert list(fr.flags) == [(f[1] == "tx") | f[7] << 3 for f in b0["frames"]]
    assert fr.data == b"".join(f[6] for f in b0["frames"])
    truth = [m for m in decoded["/plant/truth"] if m.trial == 0]
    assert np.array_equal([list(m.q) for m in truth], b0["truth"]["q"])
    assert [m.y_E for m in truth] == b0["truth"]["y_E"].tolist()
    # what the readers of the log see of the non-finite values
    got = open_log(path)
    trials = got.trials()
    assert [t["complete"] for t in trials] == [True, False]       # trial 1 was aborted
    assert trials[1]["summary"].get("cost") is None and trials[1]["summary"]["aborted"]
    step3 = trials[0]["steps"][3]
    assert np.isnan(step3["x"]).all() and np.isnan(step3["compute_us"]) and step3["miss"]


def test_the_summary_from_the_few_columns_it_needs_equals_the_full_one(written):
    """`hil analyze` without --plot keeps only SUMMARY_COLUMNS of the steps, no truth."""
    from harness.log.analyze import SUMMARY_COLUMNS, summarize
    full = summarize(open_log(written["path"]))
    light_log = open_log(written["path"], SUMMARY_COLUMNS, truth=False)
    light = summarize(light_log)
    assert json.dumps(light, default=str) == json.dumps(full, default=str)
    assert light_log.truth == {} and set(light_log.steps[0].dtype.names) == set(SUMMARY_COLUMNS) | {"trial", "_log_time"}
