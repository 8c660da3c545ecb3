"""An importer that is not ours drives the network FMU: tests/lsbus/importer.c (the
standard's text and the FMI 3 C API only; FMPy's FMI headers), compiled here with gcc. This
test plays the controller: it writes the importer's script (frames in as CAN Transmit
operations, Event Mode, fmi3DoStep) and decodes the frames that come back with cantools
against can_bridge/arm.dbc, not with our codec.

Scenario: boot-up, NMT start, SDO upload of 0x1018 of drive 1, drive 1 to Operation enabled
in mode 10 by SDO (the controlword walk 6 / 7 / 15 of cia402_master.enable), then SYNCs
with RPDO1 setpoints (TPDO1 and encoder answers checked), then time without SYNC: the
heartbeats and drive 1's SYNC watchdog (EMCY 0x8100) come out of fmi3DoStep alone.
"""
from __future__ import annotations

import math
import os
import shutil
import struct
import subprocess
from pathlib import Path

import cantools
import fmpy
import pytest

HERE = Path(__file__).resolve().parent
DBC = HERE.parents[1] / "can_bridge" / "arm.dbc"
FMI_HEADERS = Path(os.path.dirname(fmpy.__file__)) / "c-code"
PERIOD = 1e-3
COUNT = 2 * math.pi / 4096           # rad per encoder count (docs/can.md)
TORQUE_UNIT = 1e-4                   # N m per mille of 0x6076 (docs/can.md)

# CiA 402 statusword: state in bits 0-3, 5, 6
SW_MASK = 0x6F
READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED = 0x21, 0x23, 0x27


@pytest.fixture(scope="module")
def importer(tmp_path_factory) -> Path:
    if shutil.which("gcc") is None:
        pytest.skip("no gcc on this machine: the independent importer cannot be compiled")
    out = tmp_path_factory.mktemp("importer") / "importer"
    subprocess.run(["gcc", "-std=c99", "-O1", "-Wall", "-Wextra", "-Werror", f"-I{FMI_HEADERS}",
                    "-o", str(out), str(HERE / "importer.c"), "-ldl", "-lm"],
                   check=True, capture_output=True, text=True)
    return out


class Run:
    """The importer's output: every operation with its time, grouped by Event Mode entry."""

    def __init__(self, text: str):
        self.ops: list[tuple[float, str, list[str]]] = []
        self.events: list[tuple[str, list]] = []   # (init | rx | step, its operations)
        self.values: list[dict[int, float]] = []   # per event: "get" results read after it
        for line in text.splitlines():
            w = line.split()
            if w[0] == "event":
                self.events.append((w[2], []))
                self.values.append({})
            elif w[0] == "op":
                op = (float(w[1]), w[2], w[3:])
                self.ops.append(op)
                self.events[-1][1].append(op)
            elif w[0] == "f64":
                self.values[-1][int(w[2])] = float(w[3])
        self.init = self.events[0][1]
        self.rx = [ops for why, ops in self.events if why == "rx"]   # one per script "event"
        self.rx_values = [v for (why, _), v in zip(self.events, self.values) if why == "rx"]

    @staticmethod
    def frames(ops):
        """(time, id, bytes) of the CAN Transmit operations among ops."""
        out = []
        for t, kind, a in ops:
            if kind == "transmit":
                assert a[1] == "0" and a[2] == "0", f"Ide/Rtr set on {a}"
                out.append((t, int(a[0], 16), b"" if a[3] == "-" else bytes.fromhex(a[3])))
        return out


def run_importer(importer: Path, unz, script: list[str]) -> Run:
    term = unz.terminals[0]
    vr = {k: term.members[k].get("valueReference") for k in ("Rx_Data", "Rx_Clock", "Tx_Data", "Tx_Clock")}
    mode = "triggered" if term.members["Tx_Clock"].get("causality") == "output" else "timed"
    p = subprocess.run([str(importer), str(unz.library), unz.token, str(unz.root / "resources") + "/",
                        vr["Rx_Data"], vr["Rx_Clock"], vr["Tx_Data"], vr["Tx_Clock"], mode],
                       input="\n".join(script) + "\n", capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, f"importer failed ({p.returncode}):\n{p.stderr[-3000:]}"
    assert p.stdout.rstrip().splitlines()[-1].startswith("end "), p.stdout[-500:]
    return Run(p.stdout)


def sdo(node: int, cmd: int, index: int, sub: int, data: int = 0) -> str:
    return f"tx {0x600 + node:x} " + struct.pack("<BHBI", cmd, index, sub, data).hex()


def sdo_answer(frames, node: int):
    """The SDO responses of node in frames, as (command, index, sub, data)."""
    return [struct.unpack("<BHBI", d) for _, i, d in frames if i == 0x580 + node]


def test_importer_compiles_against_fmpy_headers(importer):
    assert importer.is_file()


def test_independent_importer_drives_the_fmu(importer, bus_fmu_unzipped):
    db = cantools.database.load_file(str(DBC))
    unz = bus_fmu_unzipped
    assert len(unz.terminals) == 1, [t.name for t in unz.terminals]
    out = {v.get("name"): int(v.get("valueReference")) for v in unz.md.find("ModelVariables")
           if v.get("causality") == "output" and v.tag == "Float64"}
    probes = [out[n] for n in ("q1", "q2", "q3", "tau_applied1")]

    script = ["tx 0 0100", "event",                      # 1: NMT start all
              sdo(1, 0x40, 0x1018, 1), "event",          # 2: identity
              sdo(1, 0x40, 0x1018, 2), "event",
              sdo(1, 0x2F, 0x6060, 0, 10), "event",      # 3: mode 10
              sdo(1, 0x40, 0x6061, 0), "event"]
    for cw in (0x06, 0x07, 0x0F):                        # 4: Shutdown, Switch on, Enable op.
        script += [sdo(1, 0x2B, 0x6040, 0, cw), "event", sdo(1, 0x40, 0x6041, 0), "event"]
    n_setup = script.count("event")
    # 5: SYNC j with the setpoints of step j-1 in the same burst (setpoints first); drives
    # 2 and 3 get controlword 0 (Disable voltage) and stay disabled
    torques = [0] + [1500 - 10 * j for j in range(1, 30)]
    script.append("step %g" % PERIOD)
    for j in range(len(torques)):
        if j:
            script.append("tx 201 " + struct.pack("<Hh", 0x0F, torques[j - 1]).hex())
            script += [f"tx {0x200 + n:x} " + struct.pack("<Hh", 0, 0).hex() for n in (2, 3)]
        script += [f"tx 80 {j % 240 + 1:02x}", "event", *[f"get {vr}" for vr in probes], "step %g" % PERIOD]
    # 6: no SYNC for 1.2 s, in 10 ms steps: heartbeats and the SYNC watchdog
    t_last_sync = len(torques) * PERIOD
    script += ["step 0.01"] * 120 + [sdo(1, 0x40, 0x6041, 0), "event"]
    run = run_importer(importer, unz, script)

    ev = run.rx
    assert len(ev) == n_setup + len(torques) + 1
    # power-on: the baud rate for the bus simulation (Configuration, CAN_BAUDRATE, u32 bit/s)
    # before the boot-up messages
    baud = int(next(v.get("start") for v in unz.md.find("ModelVariables") if v.get("name") == "baudrate"))
    configs = [a for _, k, a in run.init if k == "config"]
    assert configs == ([["1", struct.pack("<I", baud).hex()]] if baud else []), run.init[:2]
    assert not baud or run.init[0][1] == "config"
    init = Run.frames(run.init)
    for node in (1, 2, 3, 0x11, 0x12, 0x13, 0x20):   # boot-up (0), then pre-operational (127)
        assert [d for _, i, d in init if i == 0x700 + node][:2] == [b"\x00", b"\x7f"], (node, init)

    # SDO: 0x1018:1 vendor id 0, :2 product code 0x402; mode 10 written and read back
    e = iter(ev[1:])
    assert sdo_answer(Run.frames(next(e)), 1) == [(0x43, 0x1018, 1, 0)]
    assert sdo_answer(Run.frames(next(e)), 1) == [(0x43, 0x1018, 2, 0x402)]
    assert sdo_answer(Run.frames(next(e)), 1) == [(0x60, 0x6060, 0, 0)]
    assert sdo_answer(Run.frames(next(e)), 1) == [(0x4F, 0x6061, 0, 10)]
    for want in (READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED):
        assert sdo_answer(Run.frames(next(e)), 1) == [(0x60, 0x6040, 0, 0)]
        (cmd, idx, sub, sw), = sdo_answer(Run.frames(next(e)), 1)
        assert (cmd, idx) == (0x4B, 0x6041) and sw & SW_MASK == want, hex(sw)

    # SYNC answers: in each SYNC's event, three TPDO1 then three encoder frames
    sync_events = ev[n_setup:-1]
    angles = []
    for j, (e, val) in enumerate(zip(sync_events, run.rx_values[n_setup:])):
        frames = [(i, d) for _, i, d in Run.frames(e) if i in (0x181, 0x182, 0x183, 0x191, 0x192, 0x193)]
        assert [i for i, _ in frames] == [0x181, 0x182, 0x183, 0x191, 0x192, 0x193], (j, frames)
        msgs = {i: db.decode_message(i, d) for i, d in frames}
        d1 = msgs[0x181]
        assert d1["Statusword"] & SW_MASK == OPERATION_ENABLED, hex(d1["Statusword"])
        # ideal setpoint timing: torque actual is the setpoint that acted over the last period
        assert d1["TorqueActual"] == (torques[j - 1] if j else 0), (j, d1)
        for n in (0x182, 0x183):
            assert msgs[n]["Statusword"] & SW_MASK != OPERATION_ENABLED
            assert msgs[n]["TorqueActual"] == 0
        row = []
        for n in (0x191, 0x192, 0x193):
            m = msgs[n]
            assert m["SyncCounter"] == j % 240 + 1
            assert (m["OCF"], m["COF"], m["LIN"]) == (1, 0, 0), m
            raw = int.from_bytes(dict(frames)[n][:3], "little") & 0x3FFFF
            assert bin(raw).count("1") % 2 == 0, f"odd parity in {m}"
            row.append(m["Angle"])
        angles.append(row)
        # the FMU's own outputs after the SYNC (fmi3GetFloat64): the encoders are its true
        # angles rounded to 12 bits, the torque actual is the torque it applied
        q = [val[out[f"q{n}"]] for n in (1, 2, 3)]
        assert row == [math.floor(qi / COUNT + 0.5) % 4096 for qi in q], (j, row, q)
        assert val[out["tau_applied1"]] == pytest.approx(d1["TorqueActual"] * TORQUE_UNIT, abs=1e-12)
    assert len({r[0] for r in angles}) > 1, "joint 1 never moved under drive 1's torque"

    # without SYNC: heartbeats every 200 ms (drives operational: state 5), then drive 1's
    # SYNC watchdog after 1 s: EMCY 0x8100, and the drive in Fault
    tail = [(t, i, d) for t, i, d in Run.frames(run.ops) if t > t_last_sync + 1e-9]
    hb1 = [t for t, i, d in tail if i == 0x701]
    assert hb1 and all((d[0] & 0x7F) == 5 for t, i, d in tail if i == 0x701)
    # the FMU announces its timers as nextEventTime, so the importer meets them exactly
    assert hb1 == pytest.approx([0.2 * k for k in range(1, len(hb1) + 1)], abs=1e-9), hb1
    emcy = [(t, db.decode_message(i, d)) for t, i, d in tail if i == 0x81]
    assert emcy and emcy[0][1]["ErrorCode"] == 0x8100, emcy
    assert emcy[0][0] == pytest.approx(t_last_sync + 1.0, abs=1e-9), emcy[0][0]
    assert not [i for t, i, d in tail if i in (0x82, 0x83)], "drives 2, 3 were never enabled"
    (cmd, idx, sub, sw), = sdo_answer(Run.frames(ev[-1]), 1)
    assert (cmd, idx) == (0x4B, 0x6041) and sw & 0x4F == 0x08, hex(sw)   # Fault

    # every operation was one the standard defines for a Network FMU to send
    assert {k for _, k, _ in run.ops} <= {"transmit", "status", "config", "formaterror"}


def test_malformed_rx_operation_gives_format_error(importer, bus_fmu_unzipped):
    """An operation whose Length runs past the end of Rx_Data: the FMU answers with a Format
    Error (the standard's generic reaction to a corrupt operation) and keeps running."""
    script = ["raw 1000000040000000", "event", "tx 0 0100", sdo(1, 0x40, 0x1018, 2), "event"]
    run = run_importer(importer, bus_fmu_unzipped, script)
    fe = [a for _, k, a in run.rx[0] if k == "formaterror"]
    assert fe == [["1000000040000000"]], run.rx[0]
    assert sdo_answer(Run.frames(run.rx[1]), 1) == [(0x43, 0x1018, 2, 0x402)]


def test_bus_faults_as_status_operations(importer, bus_fmu_unzipped):
    """Item 3 seen from outside: the can_fault input and Bus Error operations change the CAN
    node state, which the FMU reports as Status operations (1 error active, 2 error passive,
    3 bus-off); a bus-off node sends nothing, not even its heartbeat, and hears nothing."""
    unz = bus_fmu_unzipped
    fault = next(v.get("valueReference") for v in unz.md.find("ModelVariables") if v.get("name") == "can_fault")
    ask = sdo(1, 0x40, 0x1018, 2)
    script = ["tx 0 0100", "event",
              f"int {fault} 1", "event", ask, "event",              # error passive: still talks
              f"int {fault} 2", "event", ask, "event", "step 0.25",  # bus-off: silent
              f"int {fault} 0", "event", ask, "event",              # back to error active
              *["buserror 181 1 1 1"] * 15, "event",                # TEC 120: still active
              *["buserror 181 1 1 1"] * 2, "event"]                 # TEC 136 > 127: passive
    run = run_importer(importer, unz, script)
    rx = run.rx
    status = [[a for _, k, a in ops if k == "status"] for ops in rx]
    answer = [sdo_answer(Run.frames(ops), 1) for ops in rx]
    want = [(0x43, 0x1018, 2, 0x402)]
    assert status[1] == [["2"]] and answer[2] == want
    assert status[3] == [["3"]] and answer[4] == []
    quiet = [op for why, ops in run.events if why == "step" for op in ops]
    assert quiet == [], quiet                                      # no heartbeat at 0.2 s
    assert status[5] == [["1"]] and answer[6] == want
    assert status[7] == [] and status[8] == [["2"]]
