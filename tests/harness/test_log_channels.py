"""The bulk protobuf encoding of the per-step channels (harness.log.channels) against the
protobuf library itself: what we encode, protobuf decodes to the same values; what
protobuf encodes (any field order, defaults omitted), we decode to the same values."""
from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from harness.log.channels import (FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, FLAG_TX, MAX_BATCH,
                                  decode_fixed, decode_frames, encode_fixed, encode_frames,
                                  frame_batches, frame_records, layout, message_class,
                                  message_trial, pack_frame)
from harness.trial import FrameBuffer

F64 = st.floats(allow_nan=True, allow_infinity=True, width=64)


def step_columns(rng, n):
    return {"trial": rng.integers(0, 1000, n), "j": np.arange(n), "x": rng.standard_normal((n, 6)),
            "dx": rng.standard_normal((n, 6)), "du": rng.standard_normal((n, 3)),
            "u": rng.standard_normal((n, 3)), "u_sent": rng.standard_normal((n, 3)),
            "compute_us": rng.uniform(0, 100, n), "slack_us": np.full(n, np.nan),
            "policy_us": rng.uniform(0, 50, n), "miss": rng.integers(0, 2, n).astype(bool),
            "enc_raw": rng.integers(-1, 4096, (n, 3)), "enc_valid": rng.integers(0, 2, (n, 3)).astype(bool),
            "final": np.arange(n) == n - 1}


def test_every_step_message_decodes_with_protobuf_to_its_values():
    rng = np.random.default_rng(1)
    cols = step_columns(rng, 50)
    msgs = encode_fixed("ControllerStep", cols)
    cls = message_class("ControllerStep")
    for i, data in enumerate(msgs):
        m = cls.FromString(data)
        for name, v in cols.items():
            got = getattr(m, name)
            want = v[i]
            if np.ndim(want):
                assert np.array_equal(np.array(list(got)), want, equal_nan=True), name
            elif isinstance(want, (float, np.floating)) and np.isnan(want):
                assert np.isnan(got), name
            else:
                assert got == want, name


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1),
                          st.lists(F64, min_size=3, max_size=3), st.lists(F64, min_size=3, max_size=3),
                          F64, F64), min_size=1, max_size=5))
def test_truth_messages_protobuf_wrote_in_any_form_decode_to_the_same_rows(rows):
    """Messages as protobuf writes them (zeros omitted, so other lengths and layouts) and in
    reverse field order decode through the fallback; ours through the fast path; all equal."""
    cls = message_class("PlantTruth")
    datas = []
    for trial, j, q, qd, xe, ye in rows:
        m = cls(trial=trial, j=j, q=q, qd=qd, x_E=xe, y_E=ye)
        datas.append(m.SerializeToString(deterministic=True))
    got = decode_fixed("PlantTruth", datas)
    ours = decode_fixed("PlantTruth", encode_fixed("PlantTruth", {
        "trial": [r[0] for r in rows], "j": [r[1] for r in rows], "q": [r[2] for r in rows],
        "qd": [r[3] for r in rows], "x_E": [r[4] for r in rows], "y_E": [r[5] for r in rows]}))
    for name in ("trial", "j", "q", "qd", "x_E", "y_E"):
        assert np.array_equal(got[name], ours[name], equal_nan=True), name
    # reversed field order: valid protobuf, not our layout
    rev = []
    for data in datas:
        m = cls.FromString(data)
        rev.append(b"".join(reversed([cls(**{f.name: getattr(m, f.name)}).SerializeToString()
                                      for f in cls.DESCRIPTOR.fields])))
    back = decode_fixed("PlantTruth", rev)
    for name in ("trial", "j", "q", "qd", "x_E", "y_E"):
        assert np.array_equal(back[name], ours[name], equal_nan=True), name


def random_frames(rng: random.Random, n: int):
    out, t = [], 1_700_000_000_000_000_000
    for i in range(n):
        t += rng.randint(0, 10**6)
        kind = rng.random()
        if kind < 0.1:
            out.append((t, "tx", 0x080, False, False, 1, bytes([i % 240 + 1]), False))   # SYNC
        elif kind < 0.13:
            out.append((t, "rx", rng.randrange(2**29), True, True, rng.randint(0, 8), b"", False))
        elif kind < 0.15:
            out.append((t, "rx", 0x7FF, False, False, 8, bytes(rng.randrange(256) for _ in range(3)), True))
        else:
            dlc = rng.randint(0, 8)
            out.append((t, rng.choice(("tx", "rx")), rng.randrange(0x800), False, False, dlc,
                        bytes(rng.randrange(256) for _ in range(dlc)), False))
    return out


@pytest.mark.parametrize("seed", range(5))
def test_frame_batches_decode_with_protobuf_to_the_frames(seed):
    rng = random.Random(seed)
    frames = random_frames(rng, 700)
    msgs = encode_frames(7, frames)
    cls = message_class("CanFrames")
    got = []
    for t0, data in msgs:
        m = cls.FromString(data)
        assert m.trial == 7 and t0 == m.t_ns[0] and 1 <= len(m.id) <= MAX_BATCH
        assert message_trial("CanFrames", data) == 7
        k = 0
        for t, fid, fl, dlc in zip(m.t_ns, m.id, m.flags, m.dlc):
            n = 0 if fl & FLAG_REMOTE else min(dlc, 8)
            got.append((t, fid, fl, dlc, m.data[k:k + n]))
            k += n
        assert k == len(m.data)
    want = []
    for t, d, fid, ext, rtr, dlc, data, err in frames:
        fl = (d == "tx") * FLAG_TX | ext * FLAG_EXTENDED | rtr * FLAG_REMOTE | err * FLAG_ERROR
        want.append((t, fid, fl, dlc, b"" if rtr else (data + bytes(8))[:min(dlc, 8)]))
    assert got == want
    # a batch starts at every SYNC the controller sent
    syncs = [i for i, f in enumerate(frames) if f[2] == 0x080 and f[1] == "tx"]
    starts = {a for a, _ in frame_batches(frame_records(frames))}
    assert set(syncs) <= starts
    # and our reader gives the same rows
    rows = decode_frames([d for _, d in msgs])
    assert [(int(r["t_ns"]), int(r["id"]), int(r["flags"]), int(r["dlc"])) for r in rows] == \
        [w[:4] for w in want]
    assert [bytes(r["data"][:len(w[4])]) for r, w in zip(rows, want)] == [w[4] for w in want]


def test_frames_protobuf_wrote_decode_through_the_fallback():
    cls = message_class("CanFrames")
    m = cls(trial=0, t_ns=[5, 6], id=[0x181, 0x7FF], flags=[0, FLAG_TX], dlc=[2, 1], data=b"\x01\x02\x09")
    rows = decode_frames([m.SerializeToString()])       # trial 0 omitted: not our layout
    assert rows["t_ns"].tolist() == [5, 6] and rows["id"].tolist() == [0x181, 0x7FF]
    assert rows["data"][0, :2].tolist() == [1, 2] and rows["data"][1, 0] == 9


def test_the_frame_buffer_records_are_the_frames_it_was_given():
    import can
    fb = FrameBuffer()
    fb.raw("tx", 0x201, b"\x0f\x00\x10\x00")
    fb(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, is_remote_frame=True, dlc=4), "rx")
    fb(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02\x03"), "rx")
    rec = frame_records(fb.take())
    assert rec["id"].tolist() == [0x201, 0x1ABCDEF, 0x123]
    assert rec["flags"].tolist() == [FLAG_TX, FLAG_EXTENDED | FLAG_REMOTE, 0]
    assert rec["dlc"].tolist() == [4, 4, 3]
    assert bytes(rec["data"][2][:3]) == b"\x01\x02\x03" and fb.take() == b""
    assert len(pack_frame(0, "rx", 1, False, False, 8, bytes(10), False)) == rec.dtype.itemsize


def test_fixed_layouts_are_what_protobuf_writes_for_every_field_present():
    """Our row bytes equal protobuf's own encoding when no field is zero (proto3 writes
    every non-default field, in field-number order, packed arrays)."""
    rng = np.random.default_rng(3)
    cols = step_columns(rng, 5)
    cols["trial"] = np.arange(1, 6)
    cols["j"] = np.arange(1, 6)
    cols["slack_us"] = np.ones(5)
    cols["miss"] = np.ones(5, bool)
    cols["final"] = np.ones(5, bool)
    cols["enc_valid"] = np.ones((5, 3), bool)
    cols["enc_raw"] = rng.integers(1, 4096, (5, 3))
    cls = message_class("ControllerStep")
    for i, data in enumerate(encode_fixed("ControllerStep", cols)):
        m = cls(**{k: (v[i].tolist() if np.ndim(v[i]) else v[i].item()) for k, v in cols.items()})
        assert m.SerializeToString(deterministic=True) == data
    assert layout("ControllerStep")[0].itemsize == len(data)


def test_schema_names_are_names():
    """A schema's name (its JSON Schema title, the protobuf message's full name) is an
    identifier: hil_oc.Name, no words after it (a description goes in `description`)."""
    import re
    from harness.log.writer import SCHEMAS
    for topic, schema in SCHEMAS.items():
        assert re.fullmatch(r"hil_oc\.[A-Z][A-Za-z]+", schema["title"]), (topic, schema["title"])
