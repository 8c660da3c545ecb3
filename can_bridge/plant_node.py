"""The stand-in hardware: three CiA 402 drives and three AS5045 encoders around one FMU.

What the controller sees on the bus is what the real arm would put there (see
docs/can.md for the frame table): drives 1-3 (EPOS4-like, cyclic synchronous torque),
encoder nodes 0x11-0x13, and one bench-only node 0x20 for the simulator's services.

Per SYNC (the plant's clock: simulated time advances only with SYNC, one control period
per SYNC; idle wall-clock time between runs is not simulated):

  1. each drive takes the torque for the period that ends at this SYNC: the target torque
     0x6071 latched from its RPDO1, saturated at max torque 0x6072 (per mille; bit 11
     "internal limit" in the statusword) and zero unless the drive is in Operation
     enabled with mode 0x6060 = 10. Setpoint timing (`setpoint_timing`):
       "ideal"   (default) a setpoint that answers SYNC j acts over [t_j, t_j+1]: the
                 plant computes that interval lazily, when SYNC j+1 arrives. The discrete
                 model x_j+1 = F(x_j, u_j) holds exactly; the FMU lags the wall clock by
                 one period in real time.
       "delayed" as real CST drives do: the setpoint received after SYNC j takes effect at
                 SYNC j+1, i.e. acts over [t_j+1, t_j+2]: x_j+2 = F(x_j+1, u_j).
     A drive whose RPDO did not arrive since the last SYNC holds its last setpoint and
     counts a missed setpoint; `rpdo_timeout` consecutive misses in Operation enabled
     -> Fault, zero torque, EMCY 0x8250.
  2. advance the FMU by one period (`doStep`), except on the first SYNC after a reset
     (or after start-up), which samples the start state x0 without stepping;
  3. send, in this order, each encoder frame (the FMU's q quantised to 12 bits, status
     bits, the answered SYNC counter), the bench truth frames if the truth stream is on,
     and TPDO1 of each drive (statusword, torque actual = the torque of the period just
     simulated; the drives' frames close the burst). PDOs are sent only by nodes in NMT
     Operational.

Controlwords (RPDO1 or SDO 0x6040) act on reception; leaving Operation enabled zeroes the
torque of the period in progress. No SYNC for `sync_timeout` seconds while a drive is in
Operation enabled (after its first SYNC) -> Fault + EMCY 0x8100 (resolution ~50 ms).

Service path (canopen, on a second bus endpoint of the same bus, filtered to NMT and the
SDO requests; its own notifier thread): NMT start/stop/pre-operational/reset node for
every node; SDO servers for the drives (0x6040, 0x6041, 0x6060 = 10 only, 0x6061,
0x6071, 0x6072, 0x6076, 0x6077, 0x603F, 0x1001, 0x1017) and the bench node:

    0x2000 u8     write 1: reset the FMU to x0 (re-applies parameter overrides); the SDO
                  response is sent after the reset, so it is the acknowledgement. The real
                  robot's equivalent is a homing move.
    0x2001 domain x0: six little-endian float64 (q1..q3, qd1..qd3); read: current x0
    0x2002 u8     truth stream: 1 = send Bench_Truth1..3 (float32 q, qd) after the
                  encoder frames of every SYNC (ground truth / ideal sensing)
    0x2003 u8     setpoint timing: 0 = ideal, 1 = delayed
    0x2004 f64    FMU time [s];  0x2005 u32 FMU steps since reset (SYNCs - 1);
    0x2006 u32    missed setpoints, summed over the three drives
    0x2007 f64    control period [s] (one FMU doStep per SYNC)
    0x2008 u32    setpoints (RPDO1) received;  0x2009 u32 frames refused (bad ID / length)

Heartbeats (0x700 + node) every `heartbeat_ms`; boot-up messages at start and after
NMT reset node.

Hooks: `on_step(step: PlantStep)` after every SYNC with the FMU's true state (in-process
ground truth, float64); `encoders.noise_std` (rad, Gaussian before quantisation),
`encoders.offsets` (magnet mounting offsets, rad) and `encoders.hook(k, sample)` to
rewrite or drop a reading (fault injection); `inject_fault(drive, code)`.

Runs in a thread (`start()`, in-process on the virtual bus) or in the foreground
(`serve_forever()`, what `hil plant --bus socketcan:vcan0` does in its own process).
The plant is anything with reset(x0=None) -> x (6,), step(tau) -> x (6,), `time` and
close(); by default `fmus.runtime.ArmFMU`.
"""
from __future__ import annotations

import logging
import math
import random
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Optional, Protocol, Sequence

import can
import numpy as np

from can_bridge import bus as canbus
from can_bridge import codec
from can_bridge.cia402 import Drive402, State, MODE_CST
from plants.errors import UserError

log = logging.getLogger(__name__)

SETPOINT_TIMINGS = ("ideal", "delayed")
_POLL = 0.05   # s: hot-loop receive timeout (watchdog resolution)


class PlantLike(Protocol):
    time: float

    def reset(self, x0: Any = None) -> np.ndarray: ...

    def step(self, tau: Sequence[float]) -> np.ndarray: ...

    def close(self) -> None: ...


class PlantStep(NamedTuple):
    """One SYNC as the plant saw it: ground truth, never sent to the controller's decode."""
    k: int              # SYNCs since the last reset (0 = the sample-only SYNC)
    counter: int        # SYNC counter
    time: float         # FMU time after the step [s]
    x: np.ndarray       # true state after the step (6,)
    tau: tuple          # torque applied over the period that ended here [N m] (3,)


@dataclass
class EncoderSample:
    """One AS5045 reading before it is framed; a hook may change any field."""
    joint: int          # 0..2
    angle: int          # counts 0..4095
    counter: int        # SYNC counter answered
    ocf: bool = True
    cof: bool = False
    lin: bool = False
    mag_inc: bool = False
    mag_dec: bool = False
    corrupt_parity: bool = False
    send: bool = True   # False: the frame is not sent (a lost reading)


EncoderHook = Callable[[int, EncoderSample], Optional[EncoderSample]]


class Encoders:
    """12-bit quantisation of the joint angles, with noise and fault-injection hooks."""

    def __init__(self, offsets: Sequence[float] | None = None, noise_std: float = 0.0,
                 seed: int | None = None) -> None:
        self.offsets = list(offsets) if offsets is not None else [0.0, 0.0, 0.0]
        self.noise_std = float(noise_std)
        self.rng = random.Random(seed)
        self.hook: Optional[EncoderHook] = None

    def frames(self, k: int, q: Sequence[float], counter: int) -> list[Optional[bytes]]:
        out: list[Optional[bytes]] = []
        noise, hook, offs = self.noise_std, self.hook, self.offsets
        for i in range(3):
            qi = q[i] + (self.rng.gauss(0.0, noise) if noise > 0.0 else 0.0)
            angle = codec.angle_to_counts(qi, offs[i])
            if hook is None:
                out.append(codec.encode_encoder(codec.ssi_word(angle), counter))
                continue
            s = hook(k, EncoderSample(i, angle, counter))
            if s is None or not s.send:
                out.append(None)
                continue
            w = codec.ssi_word(s.angle, s.ocf, s.cof, s.lin, s.mag_inc, s.mag_dec)
            if s.corrupt_parity:
                w ^= codec.PARITY
            out.append(codec.encode_encoder(w, s.counter & 0xFF))
        return out


class _DriveIO:
    """Per-drive latch state around the CiA 402 machine."""

    __slots__ = ("sm", "latched", "pending", "fresh", "armed", "consecutive_missed",
                 "missed", "rpdo_rx", "applied", "max_torque", "target_via_sdo")

    def __init__(self, max_torque: int) -> None:
        self.sm = Drive402()
        self.max_torque = max_torque
        self.clear()
        self.missed = 0
        self.rpdo_rx = 0

    def clear(self) -> None:
        self.latched = 0
        self.pending = 0
        self.fresh = False
        self.armed = False
        self.consecutive_missed = 0
        self.applied = 0


def _od(node_kind: str, heartbeat_ms: int):
    """Object dictionary of one local node (drive, encoder or bench)."""
    from canopen import objectdictionary as odm
    from canopen.objectdictionary import datatypes as dt

    od = odm.ObjectDictionary()

    def var(index, name, data_type, access="rw", default=None, sub=0):
        v = odm.ODVariable(name, index, sub)
        v.data_type, v.access_type = data_type, access
        if default is not None:
            v.default = default
        od.add_object(v)

    devtype = {"drive": 0x00020192, "encoder": 0x00010196, "bench": 0}[node_kind]
    var(0x1000, "Device type", dt.UNSIGNED32, "ro", devtype)
    var(0x1001, "Error register", dt.UNSIGNED8, "ro", 0)
    var(0x1017, "Producer heartbeat time", dt.UNSIGNED16, "rw", heartbeat_ms)
    if node_kind == "drive":
        var(0x603F, "Error code", dt.UNSIGNED16, "ro", 0)
        var(0x6040, "Controlword", dt.UNSIGNED16, "rw", 0)
        var(0x6041, "Statusword", dt.UNSIGNED16, "ro", 0)
        var(0x6060, "Modes of operation", dt.INTEGER8, "rw", 0)
        var(0x6061, "Modes of operation display", dt.INTEGER8, "ro", 0)
        var(0x6071, "Target torque", dt.INTEGER16, "rw", 0)
        var(0x6072, "Max torque", dt.UNSIGNED16, "rw", codec.TORQUE_LIMIT_PERMILLE)
        var(0x6076, "Motor rated torque", dt.UNSIGNED32, "ro", codec.RATED_TORQUE_MNM)
        var(0x6077, "Torque actual value", dt.INTEGER16, "ro", 0)
    elif node_kind == "bench":
        var(0x2000, "Bench command", dt.UNSIGNED8, "rw", 0)
        var(0x2001, "Start state x0", dt.DOMAIN, "rw")
        var(0x2002, "Truth stream", dt.UNSIGNED8, "rw", 0)
        var(0x2003, "Setpoint timing", dt.UNSIGNED8, "rw", 0)
        var(0x2004, "FMU time", dt.REAL64, "ro", 0.0)
        var(0x2005, "Steps since reset", dt.UNSIGNED32, "ro", 0)
        var(0x2006, "Missed setpoints", dt.UNSIGNED32, "ro", 0)
        var(0x2007, "Control period", dt.REAL64, "ro", 0.0)
        var(0x2008, "Setpoints received", dt.UNSIGNED32, "ro", 0)
        var(0x2009, "Bad frames", dt.UNSIGNED32, "ro", 0)
    return od


class PlantNode:
    """The stand-in arm on a bus (see the module docstring)."""

    def __init__(self, bus: str = "virtual", plant: Optional[PlantLike] = None, *,
                 fmu: Optional[str] = None, params: Optional[dict] = None,
                 x0: Optional[Sequence[float]] = None, period: float = 1e-3,
                 setpoint_timing: str = "ideal", sync_timeout: float = 1.0,
                 rpdo_timeout: int = 10, heartbeat_ms: int = 200, truth_stream: bool = False,
                 encoder_noise: float = 0.0, encoder_offsets: Optional[Sequence[float]] = None,
                 seed: Optional[int] = None, max_torque: int = codec.TORQUE_LIMIT_PERMILLE,
                 on_step: Optional[Callable[[PlantStep], None]] = None,
                 on_frame: Optional[canbus.FrameHook] = None) -> None:
        if setpoint_timing not in SETPOINT_TIMINGS:
            raise UserError(f"setpoint timing {setpoint_timing!r}: expected one of "
                            + ", ".join(SETPOINT_TIMINGS))
        if not (period > 0 and math.isfinite(period)):
            raise UserError(f"period {period!r}: expected a positive number of seconds")
        if rpdo_timeout < 1:
            raise UserError(f"rpdo_timeout {rpdo_timeout!r}: expected >= 1 SYNC periods")
        self.spec = canbus.parse_spec(bus) if isinstance(bus, str) else bus
        self.period = float(period)
        self.setpoint_timing = setpoint_timing
        self.sync_timeout = float(sync_timeout)
        self.rpdo_timeout = int(rpdo_timeout)
        self.heartbeat_ms = int(heartbeat_ms)
        self.truth_stream = bool(truth_stream)
        self.encoders = Encoders(encoder_offsets, encoder_noise, seed)
        self.step_callbacks: list[Callable[[PlantStep], None]] = [on_step] if on_step else []
        self._lock = threading.RLock()
        self._owns_plant = plant is None
        if plant is None:
            from fmus.runtime import ArmFMU
            plant = ArmFMU(path=fmu, params=params, step=self.period)
        self.plant = plant
        self.x0 = None if x0 is None else np.asarray(x0, dtype=float).reshape(6)
        self.drives = [_DriveIO(max_torque) for _ in codec.DRIVE_NODES]
        self.stats = {"sync": 0, "steps": 0, "rpdo": 0, "rpdo_ignored": 0, "bad_frames": 0,
                      "error_frames": 0, "faults": 0, "emcy": 0, "resets": 0, "tx": 0}
        self.errors: list[str] = []
        self.nmt_state = {n: codec.NMT_PREOP for n in codec.ALL_NODES}
        self._fresh = True          # next SYNC samples only
        self._k = 0
        self._tau = (0.0, 0.0, 0.0)
        self.x = np.asarray(self.plant.reset(self.x0), dtype=float)
        self._x_reset = self.x.copy()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._idle = 0.0
        self._sync_armed = False
        self._nonsync = 0
        self._emcy_queue: list[tuple[int, int, int, bytes]] = []
        hot_ids = (codec.SYNC_ID,) + codec.DRIVE_RPDO_IDS
        svc_ids = (codec.NMT_ID,) + tuple(codec.SDO_RX_BASE + n for n in codec.SDO_NODES)
        self._hot_bus = canbus.open_bus(self.spec, hot_ids)
        try:
            self.port = canbus.make_port(self._hot_bus, on_frame)
            self._svc_bus = canbus.open_bus(self.spec, svc_ids)
            if on_frame is not None:
                _hook_bus(self._svc_bus, on_frame)
            self._setup_canopen(on_frame)
        except BaseException:
            self._hot_bus.shutdown()
            raise
        self._closed = False

    # ------------------------------------------------------------------ canopen service side
    def _setup_canopen(self, on_frame) -> None:
        import canopen

        net = canopen.Network(self._svc_bus)
        net.NOTIFIER_CYCLE = 0.1   # service-thread poll: bounds the shutdown time
        if on_frame is not None:
            net.listeners.append(_RxHook(on_frame))
        self.network = net
        self.local: dict[int, Any] = {}
        for n in codec.DRIVE_NODES:
            self.local[n] = net.create_node(n, _od("drive", self.heartbeat_ms))
        for n in codec.ENCODER_NODES:
            self.local[n] = net.create_node(n, _od("encoder", self.heartbeat_ms))
        self.local[codec.BENCH_NODE] = net.create_node(codec.BENCH_NODE,
                                                       _od("bench", self.heartbeat_ms))
        for n, node in self.local.items():
            node.add_read_callback(self._make_read(n))
            node.add_write_callback(self._make_write(n))
        net.subscribe(codec.NMT_ID, self._on_nmt)   # after the nodes' own NMT handlers
        for node in self.local.values():          # boot-up message, then pre-operational,
            node.nmt.send_command(codec.NMT_RESET_NODE)        # all before the SDO servers
            node.nmt.send_command(codec.NMT_PRE_OPERATIONAL)   # answer (the controller
        net.connect()                                          # relies on that order)

    def _on_nmt(self, can_id, data, timestamp) -> None:
        if len(data) != 2:
            return
        cmd, target = data[0], data[1]
        for n, node in self.local.items():
            if target not in (0, n):
                continue
            if cmd in (codec.NMT_RESET_NODE, codec.NMT_RESET_COMMUNICATION):
                if cmd == codec.NMT_RESET_NODE and n in codec.DRIVE_NODES:
                    with self._lock:
                        d = self.drives[codec.DRIVE_NODES.index(n)]
                        d.sm.boot()
                        d.clear()
                node.nmt.send_command(codec.NMT_RESET_NODE)      # boot-up message
                node.nmt.send_command(codec.NMT_PRE_OPERATIONAL)
            self.nmt_state[n] = node.nmt._state
            if n in codec.DRIVE_NODES and self.nmt_state[n] != codec.NMT_OPERATIONAL:
                # PDOs stop: a drive that can no longer hear RPDOs disables (abort
                # connection option: disable voltage), never keeps pushing a torque
                with self._lock:
                    i = codec.DRIVE_NODES.index(n)
                    if self.drives[i].sm.state == State.OPERATION_ENABLED:
                        self._controlword(i, 0x0000)
                    self.drives[i].latched = self.drives[i].pending = 0

    def _make_read(self, n: int):
        def read(index, subindex, od, **_):
            with self._lock:
                if n in codec.DRIVE_NODES:
                    d = self.drives[codec.DRIVE_NODES.index(n)]
                    if index == 0x6041:
                        return d.sm.statusword()
                    if index == 0x6061:
                        return d.sm.mode
                    if index == 0x6060:
                        return d.sm.mode
                    if index == 0x6077:
                        return d.applied
                    if index == 0x603F:
                        return d.sm.fault_code
                    if index == 0x1001:
                        return 0x11 if d.sm.state == State.FAULT else 0
                    if index == 0x6072:
                        return d.max_torque
                    if index == 0x6071:
                        return d.latched
                elif n == codec.BENCH_NODE:
                    if index == 0x2001:
                        x0 = self.x0 if self.x0 is not None else self._x_reset
                        return struct.pack("<6d", *x0)
                    if index == 0x2002:
                        return int(self.truth_stream)
                    if index == 0x2003:
                        return SETPOINT_TIMINGS.index(self.setpoint_timing)
                    if index == 0x2004:
                        return float(self.plant.time)
                    if index == 0x2005:
                        return self._k
                    if index == 0x2006:
                        return sum(d.missed for d in self.drives)
                    if index == 0x2007:
                        return self.period
                    if index == 0x2008:
                        return self.stats["rpdo"]
                    if index == 0x2009:
                        return self.stats["bad_frames"]
            return None
        return read

    def _make_write(self, n: int):
        from canopen.sdo import SdoAbortedError

        def write(index, subindex, od, data, **_):
            if index == 0x1017:
                return
            with self._lock:
                if n in codec.DRIVE_NODES:
                    i = codec.DRIVE_NODES.index(n)
                    d = self.drives[i]
                    if index == 0x6040:
                        self._controlword(i, struct.unpack("<H", data)[0])
                    elif index == 0x6060:
                        mode = struct.unpack("<b", data)[0]
                        if mode not in (0, MODE_CST):
                            raise SdoAbortedError(0x06090030)   # value range exceeded
                        d.sm.mode = mode
                    elif index == 0x6071:
                        d.latched = struct.unpack("<h", data)[0]
                    elif index == 0x6072:
                        d.max_torque = struct.unpack("<H", data)[0]
                    else:
                        raise SdoAbortedError(0x06010002)       # read only
                elif n == codec.BENCH_NODE:
                    if index == 0x2000:
                        if data[0] == 1:
                            self.reset()
                        elif data[0] != 0:
                            raise SdoAbortedError(0x06090030)
                    elif index == 0x2001:
                        if len(data) != 48:
                            raise SdoAbortedError(0x06070010)   # length mismatch
                        x0 = struct.unpack("<6d", bytes(data))
                        if not all(math.isfinite(v) for v in x0):
                            raise SdoAbortedError(0x06090030)
                        self.x0 = np.array(x0)
                    elif index == 0x2002:
                        self.truth_stream = bool(data[0])
                    elif index == 0x2003:
                        if data[0] >= len(SETPOINT_TIMINGS):
                            raise SdoAbortedError(0x06090030)
                        self.setpoint_timing = SETPOINT_TIMINGS[data[0]]
                    else:
                        raise SdoAbortedError(0x06010002)
                else:
                    raise SdoAbortedError(0x06010002)
        return write

    # ------------------------------------------------------------------ drive logic
    def _controlword(self, i: int, cw: int) -> None:
        d = self.drives[i]
        was_enabled = d.sm.state == State.OPERATION_ENABLED
        d.sm.controlword(cw)
        if d.sm.state != State.OPERATION_ENABLED:
            d.latched = d.pending = 0
            d.applied = 0
            d.armed = False
            d.consecutive_missed = 0
            if not any(x.sm.state == State.OPERATION_ENABLED for x in self.drives):
                self._sync_armed = False   # re-armed by the first SYNC after enabling
                self._idle = 0.0
        elif not was_enabled:
            d.clear()
            self._idle = 0.0   # the SYNC watchdog counts from enabling, not from the last trial

    def _fault(self, i: int, code: int, why: str) -> None:
        d = self.drives[i]
        if d.sm.state == State.FAULT:
            return
        d.sm.fault(code)
        d.clear()
        self.stats["faults"] += 1
        self.errors.append(f"drive {codec.DRIVE_NODES[i]}: {why}")
        self._emcy_queue.append((codec.DRIVE_NODES[i], code, 0x11, why.encode()[:5]))

    def inject_fault(self, drive: int, code: int = codec.EMCY_INJECTED) -> None:
        """Fault drive `drive` (1..3) as if its hardware had failed (reliability tests)."""
        with self._lock:
            self._fault(codec.DRIVE_NODES.index(drive), code, "injected")
        self._flush_emcy()

    def _flush_emcy(self) -> None:
        while self._emcy_queue:
            node, code, reg, data = self._emcy_queue.pop(0)
            try:
                self.local[node].emcy.send(code, reg, data)
                self.stats["emcy"] += 1
            except Exception as exc:   # the service bus may be gone at shutdown
                log.warning("EMCY of node %d not sent: %s", node, exc)

    # ------------------------------------------------------------------ bench services
    def reset(self, x0: Optional[Sequence[float]] = None) -> np.ndarray:
        """Bench reset: FMU back to x0 (given, else the bench x0, else the FMU's), setpoints
        cleared; the next SYNC samples x0 without stepping."""
        with self._lock:
            if x0 is not None:
                self.x0 = np.asarray(x0, dtype=float).reshape(6)
            self.x = np.asarray(self.plant.reset(self.x0), dtype=float)
            self._x_reset = self.x.copy()
            for d in self.drives:
                d.latched = d.pending = d.applied = 0
                d.fresh = False
                d.consecutive_missed = 0
            self._fresh = True
            self._k = 0
            self._tau = (0.0, 0.0, 0.0)
            self.stats["resets"] += 1
            return self.x.copy()

    def add_step_callback(self, fn: Callable[[PlantStep], None]) -> None:
        self.step_callbacks.append(fn)

    def remove_step_callback(self, fn: Callable[[PlantStep], None]) -> None:
        self.step_callbacks.remove(fn)

    # ------------------------------------------------------------------ hot loop
    def _on_sync(self, counter: int) -> None:
        drives = self.drives
        with self._lock:
            self._sync_armed = any(d.sm.state == State.OPERATION_ENABLED for d in drives)
            self._idle = 0.0
            self._nonsync = 0
            ideal = self.setpoint_timing == "ideal"
            tau = [0.0, 0.0, 0.0]
            for i, d in enumerate(drives):
                d.sm.on_sync()
                if d.sm.state == State.OPERATION_ENABLED and d.armed:
                    if d.fresh:
                        d.consecutive_missed = 0
                    else:
                        d.missed += 1
                        d.consecutive_missed += 1
                        if d.consecutive_missed >= self.rpdo_timeout:
                            self._fault(i, codec.EMCY_RPDO_TIMEOUT, "RPDO timeout")
                d.fresh = False
                cmd = d.latched
                if not ideal:
                    cmd, d.pending = d.pending, cmd
                m = d.max_torque
                d.sm.internal_limit = cmd > m or cmd < -m
                cmd = m if cmd > m else (-m if cmd < -m else cmd)
                if not d.sm.torque_enabled:
                    cmd = 0
                d.applied = cmd
                tau[i] = cmd * codec.TORQUE_UNIT
            self.stats["sync"] += 1
            if self._fresh:
                self._fresh = False
                tau = [0.0, 0.0, 0.0]
                for d in drives:
                    d.applied = 0
            else:
                self.x = np.asarray(self.plant.step(tau), dtype=float)
                self.stats["steps"] += 1
                self._k += 1
            self._tau = tuple(tau)
            x = self.x
            k = self._k
            # order on the wire: encoders, bench truth, drive TPDOs (the drives' frames
            # close the burst; the controller uses that to spot a lost encoder reading)
            frames: list[tuple[int, Optional[bytes]]] = []
            nmt = self.nmt_state
            enc = self.encoders.frames(k, (x[0], x[1], x[2]), counter)
            for i, n in enumerate(codec.ENCODER_NODES):
                if nmt[n] == codec.NMT_OPERATIONAL and enc[i] is not None:
                    frames.append((codec.ENCODER_IDS[i], enc[i]))
            if self.truth_stream and nmt[codec.BENCH_NODE] == codec.NMT_OPERATIONAL:
                for i in range(3):
                    frames.append((codec.TRUTH_IDS[i], codec.encode_truth(x[i], x[3 + i])))
            for i, n in enumerate(codec.DRIVE_NODES):
                if nmt[n] == codec.NMT_OPERATIONAL:
                    d = drives[i]
                    frames.append((codec.DRIVE_TPDO_IDS[i],
                                   codec.encode_tpdo(d.sm.statusword(), d.applied)))
            step = PlantStep(k, counter, self.plant.time, x.copy(), self._tau)
        self.port.send_many(frames)
        self.stats["tx"] += len(frames)
        for cb in self.step_callbacks:
            cb(step)
        if self._emcy_queue:
            self._flush_emcy()

    def _on_rpdo(self, i: int, data: bytes) -> None:
        if len(data) != 4:
            self._bad(f"RPDO1 of drive {i + 1}: {len(data)} data bytes, expected 4")
            return
        cw, target = codec.decode_rpdo(data)
        with self._lock:
            if self.nmt_state[codec.DRIVE_NODES[i]] != codec.NMT_OPERATIONAL:
                self.stats["rpdo_ignored"] += 1
                return
            d = self.drives[i]
            self._controlword(i, cw)
            d.rpdo_rx += 1
            self.stats["rpdo"] += 1
            if d.sm.state == State.OPERATION_ENABLED:
                d.latched = target
                d.fresh = True
                d.armed = True
        if self._emcy_queue:
            self._flush_emcy()

    def _bad(self, why: str) -> None:
        self.stats["bad_frames"] += 1
        if len(self.errors) < 100:
            self.errors.append(why)

    def _watchdog(self, elapsed: float) -> None:
        if not self._sync_armed:
            return
        self._idle += elapsed
        if self._idle >= self.sync_timeout:
            with self._lock:
                for i, d in enumerate(self.drives):
                    if d.sm.state == State.OPERATION_ENABLED:
                        self._fault(i, codec.EMCY_SYNC_TIMEOUT, "SYNC timeout")
                self._sync_armed = False
            self._flush_emcy()

    def _loop(self) -> None:
        recv = self.port.recv
        sync_id = codec.SYNC_ID
        rpdo = {fid: i for i, fid in enumerate(codec.DRIVE_RPDO_IDS)}
        poll = min(_POLL, max(self.sync_timeout / 4, 1e-3))
        try:
            while not self._stop.is_set():
                r = recv(poll)
                if r is None:
                    self._watchdog(poll)
                    continue
                fid, data = r
                if fid == sync_id:
                    if len(data) != 1:
                        self._bad(f"SYNC: {len(data)} data bytes, expected 1")
                        continue
                    self._on_sync(data[0])
                elif fid in rpdo:
                    self._on_rpdo(rpdo[fid], data)
                    self._nonsync += 1
                    if self._nonsync >= 256:   # frames but no SYNC: watchdog still runs
                        self._nonsync = 0
                        self._watchdog(poll)
                elif fid == canbus.ERROR_FRAME:
                    self.stats["error_frames"] += 1
                else:
                    self._bad(f"CAN frame 0x{fid:03X}: not consumed by the plant")
        except Exception as exc:   # never die silently: record, make the drives safe
            log.exception("plant node loop failed")
            self.errors.append(f"plant loop failed: {type(exc).__name__}: {exc}")
            with self._lock:
                for i in range(3):
                    self._fault(i, codec.EMCY_INJECTED, "plant error")
            self._flush_emcy()
            raise

    # ------------------------------------------------------------------ lifetime
    def start(self) -> "PlantNode":
        """Run the hot loop in a daemon thread (in-process use)."""
        if self._thread is not None:
            raise RuntimeError("plant node already started")
        self._thread = threading.Thread(target=self._loop, name="plant-node", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Run the hot loop in this thread until stop() (e.g. from a signal handler)."""
        self._loop()

    def stop(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=2.0)
        self._thread = None

    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        self.stop()
        for node in self.local.values():
            try:
                node.nmt.stop_heartbeat()
            except Exception:
                pass
        try:
            self.network.disconnect()
        except Exception:
            pass
        self._hot_bus.shutdown()
        if self._owns_plant:
            self.plant.close()

    def __enter__(self) -> "PlantNode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def snapshot_stats(self) -> dict:
        with self._lock:
            out = dict(self.stats)
            out["rpdo_per_drive"] = [d.rpdo_rx for d in self.drives]
            out["missed_setpoints"] = [d.missed for d in self.drives]
            out["states"] = [d.sm.state.name for d in self.drives]
            out["k"] = self._k
            return out


class TruthRecorder:
    """In-process ground truth: collects PlantStep records from a PlantNode."""

    def __init__(self, plant: PlantNode) -> None:
        self.plant = plant
        self.steps: list[PlantStep] = []
        plant.add_step_callback(self.steps.append)

    def take(self) -> dict[str, np.ndarray]:
        steps, self.steps[:] = list(self.steps), []
        return _truth_arrays([s.counter for s in steps], [s.x for s in steps],
                             [s.k for s in steps], [s.tau for s in steps])

    def close(self) -> None:
        try:
            self.plant.remove_step_callback(self.steps.append)
        except ValueError:
            pass


class TruthListener:
    """Ground truth of a plant in another process: listens to SYNC and the bench truth
    frames (float32) on its own bus endpoint, in a thread that drains promptly. Turn the
    stream on with `ControllerNode.configure_bench(truth_stream=True)`."""

    def __init__(self, bus: str) -> None:
        self._bus = canbus.open_bus(bus, (codec.SYNC_ID,) + codec.TRUTH_IDS, rcvbuf=1 << 22)
        self.port = canbus.make_port(self._bus)
        self._counters: list[int] = []
        self._x: list[list[float]] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="truth-listener", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        cur: Optional[list[float]] = None
        counter = 0
        got = 0
        while not self._stop.is_set():
            r = self.port.recv(0.05)
            if r is None:
                continue
            fid, data = r
            if fid == codec.SYNC_ID and len(data) == 1:
                counter, cur, got = data[0], [math.nan] * 6, 0
            elif fid in codec.TRUTH_IDS and len(data) == 8 and cur is not None:
                i = codec.TRUTH_IDS.index(fid)
                cur[i], cur[3 + i] = codec.decode_truth(data)
                got |= 1 << i
                if got == 7:
                    with self._lock:
                        self._counters.append(counter)
                        self._x.append(cur)
                    cur = None

    def take(self, settle: float = 0.05) -> dict[str, np.ndarray]:
        time.sleep(settle)   # the last frames may still be in flight
        with self._lock:
            c, x = self._counters, self._x
            self._counters, self._x = [], []
        return _truth_arrays(c, x, None, None)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._bus.shutdown()


def _truth_arrays(counters, xs, ks, taus) -> dict[str, np.ndarray]:
    out = {"counter": np.asarray(counters, dtype=np.int64),
           "x": np.asarray(xs, dtype=float).reshape(-1, 6)}
    if ks is not None:
        out["k"] = np.asarray(ks, dtype=np.int64)
        out["tau"] = np.asarray(taus, dtype=float).reshape(-1, 3)
    return out


class _RxHook:
    """A can.Listener that forwards received service frames to a frame hook."""

    def __init__(self, hook) -> None:
        self.hook = hook

    def on_message_received(self, msg) -> None:
        self.hook(msg, "rx")

    def on_error(self, exc) -> None:
        pass

    def stop(self) -> None:
        pass

    def __call__(self, msg) -> None:
        self.on_message_received(msg)


def _hook_bus(bus, hook) -> None:
    """Make every send on a (service) bus visible to a frame hook."""
    send = bus.send

    def hooked(msg, timeout=None):
        send(msg, timeout)
        hook(can.Message(timestamp=time.time(), arbitration_id=msg.arbitration_id,
                         data=bytes(msg.data), is_extended_id=msg.is_extended_id,
                         is_remote_frame=msg.is_remote_frame, is_rx=False), "tx")

    bus.send = hooked
