"""The stand-in arm as the network FMU (`arm_bus.fmu`) on our bus: a drop-in for PlantNode.

The harness is the FMU's bus simulation (LS-BUS "importer with integrated bus simulation",
ideal: no arbitration, no wire time). Every frame the devices consume (SYNC, RPDO1, NMT,
SDO requests, the master's heartbeat) goes into the FMU as a CAN Transmit operation in
Rx_Data; the CAN Transmit operations of its Tx_Data go onto the bus in their order.

Time: the FMU's time is this node's clock, time.monotonic() since start, as PlantNode's
watchdogs and canopen's heartbeat threads use it (the master's heartbeat, 10 ms of wall
clock, must reach the drives' 100 ms consumer in lockstep too). Per frame handled:

  RPDO1      buffered (synchronous: it takes effect at the next SYNC), handed over with the
             next frame that is not one, in arrival order;
  SYNC       one doStep to now (the timers), then one Event Mode with the buffered RPDOs
             and the SYNC: the device steps its physics one period and answers; the
             answer goes onto the bus, then the step callbacks get a PlantStep from the
             FMU's outputs;
  others     the same at once (service frames are answered immediately).
A thread wakes for the FMU's next timer (nextEventTime: heartbeats, watchdogs). With
`start(in_sender=True)` (virtual bus, lockstep) frames are handled in the thread that
sends them, as PlantNode does.

Fault scenarios: the wire's kinds (can_bridge.faults: drop, delay, ..., bus_off) and kill
work as over PlantNode: the fault layer's port wraps this node's, and its trials are counted
at the bench's resets and trial marks (SDO writes to 0x2000, as the FMU answers them). What
the FMU cannot do is refused with a one-line UserError naming the setting: encoder noise,
start error / velocity, a plant without physics, and the encoder and drive kinds the FMU
has no input for. Those it has (emcy, fault_bit, rogue, status, parity) are its fault
injection inputs: evaluated with the layer per SYNC, set in that SYNC's Event Mode,
recorded as the Python kinds record them, cleared after it. The parameter kind (a payload
change) sets the FMU's tunable arm parameters in the Event Mode of the reset request, so
that the reset takes them. The standard's bus fault
is `set_can_fault` (Status operations).
"""
from __future__ import annotations

import logging
import math
import threading
import time
from typing import Callable, Optional, Sequence

import numpy as np

from can_bridge.device import lsbus
from can_bridge.device.bus_fmi import BusFMU
from can_bridge.device.bus_fmu import ANSWER_ORDERS, VR_INJ
from can_bridge.device.plant_node import PlantStep
from can_bridge.wire import bus as canbus
from can_bridge.wire import codec
from can_bridge.wire.ports import make_port
from can_bridge.wire.settings import AnswerOrder, SetpointTiming
from plants.errors import UserError
from plants.params import TRUE

log = logging.getLogger(__name__)

_POLL = 0.05   # s: longest sleep of the timer thread (stop() latency)
FMU_KINDS = {"emcy", "fault_bit", "rogue", "status", "parity"}   # the FMU's fault inputs
_STATUS_BITS = (("ocf", codec.OCF), ("cof", codec.COF), ("lin", codec.LIN), ("mag_inc", codec.MAG_INC),
                ("mag_dec", codec.MAG_DEC))
CONSUMED = ((codec.NMT_ID, codec.SYNC_ID, codec.MASTER_HEARTBEAT_ID) + codec.DRIVE_RPDO_IDS
            + tuple(codec.SDO_RX_BASE + n for n in codec.ALL_NODES))


def refuse(setting: str, value, why: str) -> None:
    raise UserError(f"{setting} = {value!r}: {why} (the network FMU, plant.device = \"fmu\")")


class FmuNode:
    """The arm's devices as one LS-BUS network FMU on a bus (see the module docstring)."""

    def __init__(self, bus: str = "virtual", *, fmu: Optional[str] = None, params: Optional[dict] = None,
                 x0: Optional[Sequence[float]] = None, period: float = 1e-3,
                 setpoint_timing: str | SetpointTiming = SetpointTiming.IDEAL,
                 sync_timeout: float = 1.0, sync_loss_cycles: int = 8, rpdo_timeout: int = 10,
                 heartbeat_ms: int = 200, truth_stream: bool = False, encoder_noise: float = 0.0,
                 encoder_offsets: Optional[Sequence[float]] = None, seed: Optional[int] = None,
                 start_error: float = 0.0, start_velocity: float = 0.0,
                 max_torque: int = codec.TORQUE_LIMIT_PERMILLE,
                 answer_order: str | AnswerOrder = AnswerOrder.ARBITRATION, reset: bool = True,
                 on_step: Optional[Callable[[PlantStep], None]] = None,
                 on_frame: Optional[canbus.FrameHook] = None) -> None:
        del seed   # only the encoder noise and the start error use it: refused below
        for name, v in (("plant.encoder_noise", encoder_noise), ("plant.start_error", start_error),
                        ("plant.start_velocity", start_velocity)):
            if v:
                refuse(name, v, "not modelled in the FMU's devices")
        try:
            timing = SetpointTiming(setpoint_timing)
            order = AnswerOrder(answer_order)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        offsets = [0.0, 0.0, 0.0] if encoder_offsets is None else [float(v) for v in encoder_offsets]
        settings = {"period": float(period), "sync_timeout": float(sync_timeout),
                    "sync_loss_cycles": int(sync_loss_cycles), "rpdo_timeout": int(rpdo_timeout),
                    "heartbeat_ms": int(heartbeat_ms), "answer_order": ANSWER_ORDERS.index(order.value),
                    "max_torque": int(max_torque), "truth_stream": bool(truth_stream),
                    "setpoint_delayed": timing == SetpointTiming.DELAYED, "reset_available": bool(reset),
                    **{f"encoder_offset{j + 1}": offsets[j] for j in range(3)}}
        self.period = float(period)
        # the arm's, all of them, as of the last bench reset (a reset sets them all)
        self.params = {**TRUE.as_dict(), **(params or {})}
        self.faults = None                     # no Python-side fault layer (see can_bridge.rig)
        self.step_callbacks: list[Callable[[PlantStep], None]] = [on_step] if on_step else []
        self.stats = {"sync": 0, "rpdo": 0, "events": 0, "rx": 0, "tx": 0, "error_frames": 0}
        self.errors: list[str] = []
        self.spec = canbus.parse_spec(bus) if isinstance(bus, str) else bus
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._in_sender = False
        self._rx = b""                          # buffered RPDO1 operations
        self._rpdo = frozenset(codec.DRIVE_RPDO_IDS)
        self._transmit = lsbus.transmit
        self._closed = True
        self.in_foreground = False              # serve_forever: the process is the plant
        self._mark: Optional[int] = None        # a bench write to 0x2000 awaiting its answer
        self._bus_off: list = []                # bus_off faults, acted out by the FMU itself
        self._inject: list = []                 # drive / encoder faults: the FMU's fault inputs
        self._off = False
        self.fmu = BusFMU(fmu, params=params, x0=x0, settings=settings)
        try:
            self._bus = canbus.open_bus(self.spec, CONSUMED)
            self.port = make_port(self._bus, on_frame)
        except BaseException:
            self.fmu.close()
            raise
        self._t0 = time.monotonic()
        self._closed = False
        self._send(self.fmu.boot)               # boot-up messages, before anything answers

    # ------------------------------------------------------------------ PlantNode's interface
    @property
    def on_frame(self):
        return self.port.on_frame

    @on_frame.setter
    def on_frame(self, hook) -> None:
        self.port.on_frame = hook

    def add_step_callback(self, fn: Callable[[PlantStep], None]) -> None:
        self.step_callbacks.append(fn)

    def remove_step_callback(self, fn: Callable[[PlantStep], None]) -> None:
        self.step_callbacks.remove(fn)

    def set_can_fault(self, level: int) -> None:
        """Bus fault the standard's way: 0 none, 1 error passive, 2 bus-off (Status operations;
        nothing sent while bus-off)."""
        with self._lock:
            self.fmu.set_can_fault(level)
            self._send(self.fmu.event(b""))

    def install_faults(self, layer) -> None:
        """A can_bridge.faults.FaultLayer before start(): wire faults (and kill) at the port, bus_off
        and the kinds in FMU_KINDS as the FMU's inputs; anything else refused."""
        from can_bridge.faults.port import FaultyPort

        if self._thread is not None:
            raise RuntimeError("install the fault layer before the FMU node starts")
        python_side = [a for a in layer.encoder + layer.drive if a.spec.kind not in FMU_KINDS]
        if python_side:
            refuse("faults", sorted({a.spec.kind for a in python_side}),
                   "not modelled in the FMU's devices (its fault inputs: " + ", ".join(sorted(FMU_KINDS)) + ")")
        self._inject = layer.drive + layer.encoder
        # bus-off the standard's way: the FMU's CAN controller goes bus-off (its can_fault
        # input; a Status operation, nothing in or out), not frames dropped at the port
        self._bus_off = [a for a in layer.wire if a.spec.kind == "bus_off"]
        layer.wire = [a for a in layer.wire if a.spec.kind != "bus_off"]
        layer.node, self.faults = self, layer
        layer.port = self.port = FaultyPort(self.port, layer)

    @staticmethod
    def _bench_mark(fid: int, data: bytes) -> Optional[int]:
        """The value of an expedited SDO download to the bench's 0x2000:0, else None."""
        if fid == codec.SDO_RX_BASE + codec.BENCH_NODE:
            if len(data) == 8 and data[0] & 0xE2 == 0x22 and data[1:4] == b"\x00\x20\x00":
                return data[4]
        return None

    def _trial_mark(self, fid: int, data: bytes, tx: bytes) -> None:
        """The bench's 0x2000 (1: reset, 2: a trial without one), once the FMU accepted it."""
        if fid == codec.SDO_RX_BASE + codec.BENCH_NODE:
            self._mark = self._bench_mark(fid, data)
        if self._mark is not None:
            for i, d in lsbus.frames(tx):
                if i == codec.SDO_TX_BASE + codec.BENCH_NODE and d[1:3] == b"\x00\x20":
                    if d[0] == 0x60 and self._mark in (1, 2):
                        # the layer's param kinds set self.params (already in the FMU)
                        self.faults.new_trial(self, reset=self._mark == 1)
                    self._mark = None

    def snapshot_stats(self) -> dict:
        with self._lock:
            out = dict(self.stats)
            out["k"], out["counter"] = self.fmu.sync_info()
            out["tec"] = self.fmu.get_int("tec")
            out["can_status"] = self.fmu.get_int("can_status")
            return out

    # ------------------------------------------------------------------ the hot path
    def _send(self, tx: bytes) -> None:
        if tx:
            frames = lsbus.frames(tx)
            self.port.send_many(frames)
            self.stats["tx"] += len(frames)

    def _can_state(self) -> None:
        """The FMU's CAN controller bus-off while a bus_off fault fires (see install_faults)."""
        layer = self.faults
        on = False
        for a in self._bus_off:
            if a.fires(layer.trial, layer.step):
                on = True
                if not self._off:
                    layer.record(a, "bus_off", detail="the FMU's CAN controller is bus-off "
                                                      "(LS-BUS Status BUS_OFF): nothing in or out")
        if on != self._off:
            self._off = on
            self.fmu.set_can_fault(2 if on else 0)

    def _injections(self) -> tuple[dict, list]:
        """The fault inputs {value reference: value} for this SYNC and what to record after it
        as the Python kinds record it (the same hook order: drives, then encoders)."""
        layer, out, rec = self.faults, {}, []
        trial, step = layer.trial, layer.step
        for i in range(3):
            for a in layer.drive:
                if i not in a.what or not a.fires(trial, step):
                    continue
                kind = a.spec.kind
                if kind == "rogue":
                    new = int(round(a.spec.param("torque") / codec.TORQUE_UNIT))
                    out[VR_INJ + 6 + i], out[VR_INJ + 9 + i] = 1, new
                    rec.append((a, "rogue", new * codec.TORQUE_UNIT, (i, new)))
                    continue
                code = a.spec.param("code")
                if VR_INJ + i not in out:   # the first that fires: the one that can act
                    out[VR_INJ + i], out[VR_INJ + 3 + i] = code, int(kind == "fault_bit")
                    # recorded only if it acted (drive_injected): the drive may enter or leave
                    # Fault in this very SYNC (an RPDO timeout, a fault reset) before it acts
                    rec.append((a, kind, code, f"drive {i + 1}: Fault, code 0x{code:04X}"
                                + ("" if kind == "emcy" else " (no EMCY)"), i))
                if not self.fmu.get_int(f"drive_error{i + 1}"):
                    break   # it faults the drive: the kinds after it do not act (FaultLayer._drive_hook)
        for j in range(3):
            for a in layer.encoder:
                if j not in a.what or not a.fires(trial, step):
                    continue
                if a.spec.kind == "parity":
                    out[VR_INJ + 18 + j] = 1
                    rec.append((a, "parity", math.nan, f"encoder {j + 1}"))
                    continue
                mask, bits, said = out.get(VR_INJ + 12 + j, 0), out.get(VR_INJ + 15 + j, 0), []
                for name, bit in _STATUS_BITS:
                    v = a.spec.params.get(name)
                    if v is not None:
                        mask, bits = mask | bit, (bits | bit) if v else (bits & ~bit)
                        said.append(f"{name}={int(v)}")
                out[VR_INJ + 12 + j], out[VR_INJ + 15 + j] = mask, bits
                rec.append((a, "status", math.nan, f"encoder {j + 1}: " + " ".join(said)))
        return out, rec

    def _record(self, rec: list) -> None:
        """After the SYNC: the records of _injections that acted (a drive fault: the FMU's
        drive_injected; a rogue drive's command from the FMU)."""
        acted = None
        for a, action, value, detail, *drive in rec:
            if drive:
                if acted is None:
                    acted = self.fmu.get_int("drive_injected")
                if not acted >> drive[0] & 1:
                    continue
            if isinstance(detail, tuple):
                i, new = detail
                detail = f"drive {i + 1}: {new} per mille, commanded {self.fmu.get_int(f'drive_commanded{i + 1}')}"
            self.faults.record(a, action, value=value, detail=detail)

    def _handle(self, fid: int, data: bytes) -> None:
        if self._bus_off:
            self._can_state()
        if fid in self._rpdo:
            self._rx += self._transmit(fid, data)
            self.stats["rpdo"] += 1
            return
        if fid == canbus.ERROR_FRAME:
            self.stats["error_frames"] += 1
            return
        fmu = self.fmu
        rx, self._rx = self._rx + self._transmit(fid, data), b""
        self._send(fmu.step_to(time.monotonic() - self._t0))
        inputs = None
        if self._inject and fid == codec.SYNC_ID:
            inputs, rec = self._injections()
        params = None
        if self.faults is not None and self.faults.params and self._bench_mark(fid, data) == 1:
            # a reset request: the next trial's parameters go in first, so that this reset
            # takes them (the FMU's arm parameters are tunable up to the reset)
            params = self.faults.next_params(self.params)
        tx = fmu.event(rx, inputs, params)
        if inputs:   # one SYNC's worth: cleared after it
            fmu.set_ints(dict.fromkeys(inputs, 0))
            self._record(rec)
        if self.faults is not None:   # before the answer leaves, as PlantNode's bench reset
            self._trial_mark(fid, data, tx)
        self._send(tx)
        self.stats["events"] += 1
        if fid == codec.SYNC_ID:
            self.stats["sync"] += 1
            callbacks = self.step_callbacks
            if callbacks:
                x, tau = fmu.truth()
                k, counter = fmu.sync_info()
                step = PlantStep(k, counter, k * self.period, np.array(x), tau)
                for cb in callbacks:
                    cb(step)

    def _pump(self) -> None:
        """Handle everything queued (in the sending thread: in-sender delivery)."""
        if self._stop.is_set():
            return
        with self._lock:
            recv = self.port.recv
            while True:
                r = recv(0.0)
                if r is None:
                    return
                self.stats["rx"] += 1
                self._handle(*r)

    def _timers(self) -> None:
        with self._lock:
            self._send(self.fmu.step_to(time.monotonic() - self._t0))

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                wait = min(_POLL, max(0.0, self.fmu.next_event - (time.monotonic() - self._t0)))
                if self._in_sender:
                    if wait > 0:
                        self._stop.wait(wait)
                    with self._lock:
                        self._pump()
                        if time.monotonic() - self._t0 >= self.fmu.next_event:
                            self._timers()
                    continue
                r = self.port.recv(wait)
                with self._lock:
                    if r is not None:
                        self.stats["rx"] += 1
                        self._handle(*r)
                    if time.monotonic() - self._t0 >= self.fmu.next_event:
                        self._timers()
        except Exception as exc:   # never die silently
            log.exception("FMU node loop failed")
            self.errors.append(f"FMU node loop failed: {type(exc).__name__}: {exc}")
            raise

    # ------------------------------------------------------------------ lifetime
    def start(self, in_sender: bool = False) -> "FmuNode":
        if self._thread is not None:
            raise RuntimeError("FMU node already started")
        if in_sender:
            if not isinstance(self._bus, canbus.VirtualBus):
                raise UserError(f"FMU node on {self.spec.text}: in-sender delivery needs the virtual bus")
            self._in_sender = True
            self._bus.deliver_in_sender(self._pump)
        self._thread = threading.Thread(target=self._loop, name="fmu-node", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self.in_foreground = True
        self._loop()

    def stop(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=2.0)
        self._thread = None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.stop()
        with self._lock:
            self._bus.shutdown()
            self.fmu.close()

    def __enter__(self) -> "FmuNode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
