"""The struct codec against the DBC (through cantools), AS5045 parity and validity."""
from __future__ import annotations

import math
import struct
from importlib import resources

import cantools
import pytest
from hypothesis import given, settings, strategies as st

from can_bridge.wire import codec
from plants.errors import UserError
from plants.params import TORQUE_LIMIT

DB = cantools.database.load_file(str(resources.files("can_bridge") / "arm.dbc"))
settings.register_profile("can", max_examples=300, deadline=None)
settings.load_profile("can")

u16 = st.integers(0, 0xFFFF)
torque_pm = st.integers(-codec.TORQUE_LIMIT_PERMILLE, codec.TORQUE_LIMIT_PERMILLE)
bit = st.booleans()


def msg(fid):
    return DB.get_message_by_frame_id(fid)


def test_dbc_describes_exactly_the_bus():
    assert {m.frame_id: m.length for m in DB.messages} == codec.FRAME_LENGTHS
    assert all(not m.is_extended_frame for m in DB.messages)


def test_dbc_ids_follow_the_predefined_connection_set():
    assert msg(0x000).name == "NMT" and msg(0x080).name == "SYNC"
    for i, n in enumerate(codec.DRIVE_NODES):
        assert msg(0x180 + n).name == f"Drive{i + 1}_TPDO1"
        assert msg(0x200 + n).name == f"Drive{i + 1}_RPDO1"
        assert msg(0x080 + n).name == f"Drive{i + 1}_EMCY"
        assert msg(0x700 + n).name == f"Drive{i + 1}_Heartbeat"
    for i, n in enumerate(codec.ENCODER_NODES):
        assert msg(0x180 + n).name == f"Encoder{i + 1}_Angle"
        assert msg(0x700 + n).name == f"Encoder{i + 1}_Heartbeat"
    assert [msg(f).name for f in codec.TRUTH_IDS] == ["Bench_Truth1", "Bench_Truth2",
                                                      "Bench_Truth3"]


@given(u16, torque_pm)
def test_rpdo_matches_dbc(cw, p):
    data = codec.encode_rpdo(cw, p)
    m = msg(codec.DRIVE_RPDO_IDS[1])
    assert data == m.encode({"Controlword": cw, "TargetTorque": p})
    assert m.decode(data) == {"Controlword": cw, "TargetTorque": p}
    assert codec.decode_rpdo(data) == (cw, p)


@given(u16, st.integers(-32768, 32767))
def test_tpdo_matches_dbc(sw, p):
    data = codec.encode_tpdo(sw, p)
    m = msg(codec.DRIVE_TPDO_IDS[2])
    assert data == m.encode({"Statusword": sw, "TorqueActual": p})
    assert codec.decode_tpdo(data) == (sw, p)


@given(st.integers(0, 4095), bit, bit, bit, bit, bit, st.integers(0, 255))
def test_encoder_matches_dbc(angle, ocf, cof, lin, inc, dec, counter):
    word = codec.ssi_word(angle, ocf, cof, lin, inc, dec)
    data = codec.encode_encoder(word, counter)
    m = msg(codec.ENCODER_IDS[0])
    sig = m.decode(data)
    assert sig == {"Parity": word & 1, "MagDEC": int(dec), "MagINC": int(inc), "LIN": int(lin),
                   "COF": int(cof), "OCF": int(ocf), "Angle": angle, "SyncCounter": counter}
    assert m.encode(sig) == data
    r = codec.decode_encoder(data)
    assert (r.angle, r.counter) == (angle, counter)
    assert r.valid == (ocf and not cof and not lin)
    assert r.status & codec.PARITY_ERROR == 0
    assert bool(r.status & codec.MAG_INC) == inc and bool(r.status & codec.MAG_DEC) == dec


@given(st.floats(width=32, allow_nan=False, allow_infinity=False),
       st.floats(width=32, allow_nan=False, allow_infinity=False))
def test_truth_matches_dbc(q, qd):
    data = codec.encode_truth(q, qd)
    m = msg(codec.TRUTH_IDS[0])
    assert data == m.encode({"q": q, "qd": qd})
    assert codec.decode_truth(data) == (q, qd)
    assert m.decode(data) == {"q": q, "qd": qd}


def test_truth_refuses_what_float32_cannot_carry():
    for bad in ((math.inf, 0.0), (0.0, math.nan), (1e39, 0.0)):
        with pytest.raises(codec.RangeError):
            codec.encode_truth(*bad)


@given(st.integers(1, 240))
def test_sync_matches_dbc(c):
    assert codec.encode_sync(c) == msg(codec.SYNC_ID).encode({"Counter": c})
    assert codec.decode_sync(codec.encode_sync(c)) == c


def test_sync_counter_runs_1_to_240():
    assert [codec.sync_counter(j) for j in (0, 1, 239, 240, 241)] == [1, 2, 240, 1, 2]
    for bad in (0, 241):
        with pytest.raises(codec.RangeError):
            codec.encode_sync(bad)


@given(st.sampled_from([1, 2, 0x80, 0x81, 0x82]), st.integers(0, 127))
def test_nmt_matches_dbc(cmd, node):
    data = codec.encode_nmt(cmd, node)
    assert data == msg(codec.NMT_ID).encode({"Command": cmd, "NodeId": node})
    assert codec.decode_nmt(data) == (cmd, node)


@given(u16, st.integers(0, 255), st.binary(min_size=5, max_size=5))
def test_emcy_matches_dbc(code, reg, manu):
    data = codec.encode_emcy(code, reg, manu)
    sig = msg(0x081).decode(data)
    assert (sig["ErrorCode"], sig["ErrorRegister"]) == (code, reg)
    assert sig["Manufacturer"] == int.from_bytes(manu, "little")
    assert codec.decode_emcy(data) == (code, reg, manu)


@given(st.sampled_from([0, 4, 5, 127]), bit)
def test_heartbeat_matches_dbc(state, toggle):
    data = codec.encode_heartbeat(state, toggle)
    assert msg(0x701).decode(data, decode_choices=False) == {"State": state, "Toggle": int(toggle)}
    assert codec.decode_heartbeat(data) == state


# ------------------------------------------------------------------ AS5045 parity, validity
def test_parity_is_even_over_all_18_bits_for_every_word():
    for w17 in range(1 << 17):
        word = (w17 << 1) | codec.as5045_parity(w17)
        assert word.bit_count() % 2 == 0
        assert codec.ssi_parity_ok(word)


@given(st.integers(0, 4095), st.integers(0, 17))
def test_any_single_bit_error_is_caught(angle, bitpos):
    word = codec.ssi_word(angle)
    bad = word ^ (1 << bitpos)
    assert not codec.ssi_parity_ok(bad)
    r = codec.decode_encoder(codec.encode_encoder(bad, 1))
    assert not r.valid and r.status & codec.PARITY_ERROR


def test_validity_rules():
    ok = codec.ssi_word(100)
    assert codec.ssi_valid(ok)
    assert not codec.ssi_valid(codec.ssi_word(100, ocf=False))     # offset comp. not finished
    assert not codec.ssi_valid(codec.ssi_word(100, cof=True))      # CORDIC overflow
    assert not codec.ssi_valid(codec.ssi_word(100, lin=True))      # linearity alarm
    assert codec.ssi_valid(codec.ssi_word(100, mag_inc=True, mag_dec=True))   # reported only
    assert codec.ssi_word(0b101, ocf=True) == (0b101 << 6) | (1 << 5) | 1  # parity of 3 ones


def test_ssi_word_layout_msb_first():
    # D11 is bit 17, D0 bit 6, then OCF COF LIN MagINC MagDEC PAR
    w = codec.ssi_word(0x800, ocf=False)
    assert w == (1 << 17) | 1
    assert codec.ssi_word(1, ocf=False) == (1 << 6) | 1


# ------------------------------------------------------------------ scaling and refusals
def test_torque_scaling_and_box():
    assert codec.TORQUE_LIMIT_PERMILLE == 2000
    assert codec.torque_to_permille(TORQUE_LIMIT) == 2000
    assert codec.torque_to_permille(-TORQUE_LIMIT) == -2000
    assert codec.torque_to_permille(0.01234) == 123
    assert codec.torque_to_permille(-0.00004) == 0
    assert codec.torque_to_permille(0.00006) == 1
    assert codec.permille_to_torque(1500) == pytest.approx(0.15)
    for bad in (TORQUE_LIMIT * 1.001, -0.3, math.nan, math.inf):
        with pytest.raises(codec.RangeError):
            codec.torque_to_permille(bad)
    with pytest.raises(codec.RangeError):
        codec.encode_rpdo(0x0F, 2001)
    with pytest.raises(codec.RangeError):
        codec.encode_rpdo(0x10000, 0)


@given(st.floats(-TORQUE_LIMIT, TORQUE_LIMIT))
def test_quantisation_error_is_at_most_half_a_step(tau):
    p = codec.torque_to_permille(tau)
    assert abs(p * codec.TORQUE_UNIT - tau) <= codec.TORQUE_UNIT / 2 + 1e-15
    codec.encode_rpdo(0x0F, p)   # always encodable


def test_angle_quantisation():
    assert codec.angle_to_counts(0.0) == 0
    assert codec.angle_to_counts(-math.pi / 4) == 3584
    assert codec.angle_to_counts(math.pi) == 2048
    assert codec.angle_to_counts(2 * math.pi - 1e-9) == 0
    assert codec.angle_to_counts(codec.COUNT * 0.49) == 0
    assert codec.angle_to_counts(codec.COUNT * 0.51) == 1


def test_bad_frames_are_clear_errors():
    with pytest.raises(codec.FrameError, match="0x194: identifier not on the arm bus"):
        codec.check_frame(0x194, b"\0\0\0\0")
    with pytest.raises(codec.FrameError, match="3 data bytes, expected 4"):
        codec.check_frame(0x191, b"\0\0\0")
    with pytest.raises(UserError):
        codec.decode_encoder(b"\0\0\0")
    with pytest.raises(codec.FrameError):
        codec.decode_rpdo(b"\0" * 5)
    codec.check_frame(0x191, b"\0\0\0\0")
    assert issubclass(codec.FrameError, UserError)


def test_frame_names():
    assert codec.frame_name(0x080) == "SYNC"
    assert codec.frame_name(0x202) == "RPDO1[2]"
    assert codec.frame_name(0x193) == "ENC[3]"
    assert codec.frame_name(0x2A0) == "TRUTH[2]"
    assert codec.frame_name(0x5A0) == "SDO_TX[0x20]"
    assert codec.frame_name(0x711) == "HB[0x11]"


def test_encoder_frame_reserved_bits_are_zero():
    data = codec.encode_encoder(codec.ssi_word(4095, True, True, True, True, True), 240)
    (v,) = struct.unpack("<I", data)
    assert (v >> 18) & 0x3F == 0


def test_bus_bits():
    assert codec.frame_bits(1) == 55 and codec.frame_bits(4) == 79 and codec.frame_bits(8) == 111
    assert codec.frame_bits(8, stuffing=True) == 111 + 24
    assert codec.step_bits() == 55 + 9 * 79
    assert codec.step_bits(truth=True) == codec.step_bits() + 3 * 111
