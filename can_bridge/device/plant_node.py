"""The stand-in hardware: three CiA 402 drives and three AS5045 encoders around one FMU.

What the controller sees on the bus is what the real arm would put there (see
docs/can.md for the frame table): drives 1-3 (EPOS4-like, cyclic synchronous torque),
encoder nodes 0x11-0x13, and one bench-only node 0x20 for the simulator's services.

Per SYNC (the plant's clock: simulated time advances only with SYNC, one control period
per SYNC; idle wall-clock time between runs is not simulated):

  0. RPDO1 is synchronous (transmission type 1): what a drive received since the last SYNC
     (the latest frame; CiA 301's buffer) takes effect now, controlword and target torque;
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
  3. send the answer: each encoder frame (the FMU's q quantised to 12 bits, status bits,
     the answered SYNC counter), the bench truth frames if the truth stream is on, and TPDO1
     of each drive (statusword, torque actual = the torque of the period just simulated),
     in `answer_order`: "arbitration" (default: by CAN id, as devices answering one SYNC
     reach a real bus: the drives' 0x181-0x183 first), "encoders-first" or "interleaved".
     PDOs are sent only by nodes in NMT Operational.

Controlwords by SDO (0x6040) act on reception, by RPDO1 at the next SYNC; leaving Operation
enabled zeroes the torque of the period in progress. Watchdogs of a drive in Operation enabled, as its master
configures them (the controller writes both before every trial):
  - SYNC: no SYNC for `sync_loss_cycles` communication cycles (0x1006, us) after the first
    SYNC since enabling -> Fault + EMCY 0x8100; with 0x1006 = 0 (SYNC not periodic, as in
    lockstep) after `sync_timeout` seconds instead;
  - heartbeat consumer (0x1016:1 = master node id << 16 | ms): once the master's heartbeat
    has been heard, no heartbeat for that long -> Fault + EMCY 0x8130.
The hot loop wakes for the earliest watchdog deadline, so a reaction takes the configured
time plus the host's scheduling delay.

SYNC: with a counter (DLC 1, what the controller sends) or without (DLC 0, CiA 301's
plain SYNC): then the plant counts on from the last counter it heard, 1..240 (0x1019), and
the encoders report that count.

Service path (canopen, on a second bus endpoint of the same bus, filtered to NMT and the
SDO requests; its own notifier thread): NMT start/stop/pre-operational/reset node/reset
communication for every node; an SDO server on every node (`plant_services`; the objects:
`od.DRIVE`, `od.ENCODER`, `od.BENCH`, the EDS files beside it), none in NMT Stopped. The
bench node's services:

    0x2000 u8     write 1: reset the FMU to x0 (re-applies parameter overrides); the SDO
                  response is sent after the reset, so it is the acknowledgement. The real
                  robot's equivalent is a homing move. Write 2: a trial starts where the arm
                  is (after the controller homed it): counted by the fault layer, no reset.
    0x2001 domain x0: six little-endian float64 (q1..q3, qd1..qd3); read: current x0
    0x2002 u8     truth stream: 1 = send Bench_Truth1..3 (float32 q, qd) after the
                  encoder frames of every SYNC (ground truth / ideal sensing)
    0x2003 u8     setpoint timing: 0 = ideal, 1 = delayed
    0x2004 f64    FMU time [s];  0x2005 u32 FMU steps since reset (SYNCs - 1);
    0x2006 u32    missed setpoints, summed over the three drives
    0x2007 f64    control period [s] (one FMU doStep per SYNC)
    0x2008 u32    setpoints (RPDO1) received;  0x2009 u32 frames refused (bad ID / length)
    0x200A u8     reset available: 0 with `reset=False` (`hil plant --no-reset`): the bench
                  refuses 0x2000 (abort 0x08000022) and the arm stays where a trial left it,
                  coasting under friction and cables when SYNC resumes, as a robot does

Heartbeats (0x700 + node) every `heartbeat_ms`; boot-up messages at start and after
NMT reset node.

Hooks: `on_step(step: PlantStep)` after every SYNC with the FMU's true state (in-process
ground truth, float64); `encoders.noise_std` (rad, Gaussian before quantisation),
`encoders.offsets` (magnet mounting offsets, rad) and `encoders.hook(k, sample)` to
rewrite or drop a reading (fault injection); `inject_fault(drive, code)`.

Runs in a thread (`start()`, in-process on the virtual bus) or in the foreground
(`serve_forever()`, what `hil plant --bus socketcan:vcan0` does in its own process). The
master's heartbeat is consumed on the hot path; on SocketCAN the hot path wakes for SYNC
only (`ports.PacedPort`): RPDOs and heartbeats wait on their own socket until the next SYNC,
as a synchronous RPDO does, so a step costs the process one wake-up.
The plant is anything with reset(x0=None) -> x (6,), step(tau) -> x (6,), `time` and
close(); by default `fmus.runtime.ArmFMU`.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any, Callable, NamedTuple, Optional, Protocol, Sequence

import numpy as np

from can_bridge.wire import bus as canbus
from can_bridge.wire import codec
from can_bridge.wire import od as objects   # "od" is the name canopen gives its callback argument
from can_bridge.device.cia402 import Drive402, State
from can_bridge.device.encoders import Encoders
from can_bridge.wire.node import CanNode
from can_bridge.wire.ports import PacedPort, SocketcanPort, make_port
from can_bridge.device.plant_services import PdoChannel, PlantServices
from can_bridge.wire.settings import AnswerOrder, SetpointTiming
from fmus.runtime import ArmFMU
from plants.errors import UserError

log = logging.getLogger(__name__)

RCVBUF = 1 << 20   # bytes per SocketCAN socket (see __init__)
_POLL = 0.05   # s: longest hot-loop receive timeout (stop() latency)


# slots: encoders 0-2, truth 3-5, drives 6-8; arbitration = ascending CAN id
_ORDERS = {AnswerOrder.ARBITRATION: (6, 7, 8, 0, 1, 2, 3, 4, 5),
           AnswerOrder.ENCODERS_FIRST: (0, 1, 2, 3, 4, 5, 6, 7, 8),
           AnswerOrder.INTERLEAVED: (0, 6, 1, 7, 2, 8, 3, 4, 5)}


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


class _DriveIO:
    """Per-drive latch state around the CiA 402 machine."""

    __slots__ = ("sm", "latched", "pending", "fresh", "armed", "consecutive_missed",
                 "missed", "rpdo_rx", "applied", "max_torque", "cycle_us", "hb_node", "hb_ms",
                 "rpdo", "tpdo", "history", "rx")

    def __init__(self, max_torque: int) -> None:
        self.sm = Drive402()
        self.max_torque = max_torque
        self.clear()
        self.missed = 0
        self.rpdo_rx = 0
        self.boot_communication()

    def boot_communication(self) -> None:
        """The communication objects as after power-on: no watchdog configured, the
        predefined PDOs, an empty error history."""
        self.cycle_us = 0     # 0x1006
        self.hb_node = 0      # 0x1016:1
        self.hb_ms = 0
        self.rpdo = PdoChannel(codec.RPDO1_BASE, objects.RPDO1_LAYOUT)
        self.tpdo = PdoChannel(codec.TPDO1_BASE, objects.TPDO1_LAYOUT, objects.PDO_NO_RTR)
        self.history: list[int] = []   # 0x1003, newest first

    def clear(self) -> None:
        self.latched = 0
        self.pending = 0
        self.rx = None        # RPDO1 received since the last SYNC: (controlword, target)
        self.fresh = False
        self.armed = False
        self.consecutive_missed = 0
        self.applied = 0


class PlantNode(PlantServices, CanNode):
    """The stand-in arm on a bus (see the module docstring)."""

    def __init__(self, bus: str = "virtual", plant: Optional[PlantLike] = None, *,
                 fmu: Optional[str] = None, params: Optional[dict] = None,
                 x0: Optional[Sequence[float]] = None, period: float = 1e-3,
                 setpoint_timing: str | SetpointTiming = SetpointTiming.IDEAL,
                 sync_timeout: float = 1.0, sync_loss_cycles: int = 8,
                 rpdo_timeout: int = 10, heartbeat_ms: int = 200, truth_stream: bool = False,
                 encoder_noise: float = 0.0, encoder_offsets: Optional[Sequence[float]] = None,
                 seed: Optional[int] = None, start_error: float = 0.0, start_velocity: float = 0.0,
                 max_torque: int = codec.TORQUE_LIMIT_PERMILLE,
                 answer_order: str | AnswerOrder = AnswerOrder.ARBITRATION, reset: bool = True,
                 on_step: Optional[Callable[[PlantStep], None]] = None,
                 on_frame: Optional[canbus.FrameHook] = None) -> None:
        try:
            setpoint_timing = SetpointTiming(setpoint_timing)
        except ValueError:
            raise UserError(f"setpoint timing {setpoint_timing!r}: expected one of "
                            + ", ".join(t.value for t in SetpointTiming)) from None
        try:
            self.answer_order = AnswerOrder(answer_order)
        except ValueError:
            raise UserError(f"answer order {answer_order!r}: expected one of "
                            + ", ".join(o.value for o in AnswerOrder)) from None
        self.can_reset = bool(reset)
        if not (period > 0 and math.isfinite(period)):
            raise UserError(f"period {period!r}: expected a positive number of seconds")
        if isinstance(rpdo_timeout, bool) or not isinstance(rpdo_timeout, int) or rpdo_timeout < 1:
            raise UserError(f"rpdo_timeout {rpdo_timeout!r}: expected an integer >= 1 SYNC periods")
        if isinstance(sync_loss_cycles, bool) or not isinstance(sync_loss_cycles, int) or sync_loss_cycles < 1:
            raise UserError(f"sync_loss_cycles {sync_loss_cycles!r}: expected an integer >= 1")
        if not (isinstance(sync_timeout, (int, float)) and math.isfinite(sync_timeout)
                and sync_timeout > 0):
            raise UserError(f"sync_timeout {sync_timeout!r}: expected a positive finite number "
                            "of seconds")
        if not (isinstance(heartbeat_ms, int) and heartbeat_ms > 0):
            raise UserError(f"heartbeat_ms {heartbeat_ms!r}: expected a positive integer")
        self.period = float(period)
        self.setpoint_timing = setpoint_timing
        self.sync_timeout = float(sync_timeout)
        self.sync_loss_cycles = sync_loss_cycles
        self.rpdo_timeout = int(rpdo_timeout)
        self.heartbeat_ms = int(heartbeat_ms)
        self.truth_stream = bool(truth_stream)
        self.encoders = Encoders(encoder_offsets, encoder_noise, seed)
        for name, v in (("start_error", start_error), ("start_velocity", start_velocity)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v < math.inf:
                raise UserError(f"{name} {v!r}: expected a finite number >= 0")
        # where a bench reset lands: x0 plus up to start_error counts and start_velocity rad/s
        # per joint (uniform), as homing leaves a robot; its own stream, so the encoder
        # noise of a seed is the same with and without it
        self.start_error, self.start_velocity = float(start_error), float(start_velocity)
        self._start_rng = np.random.default_rng([0 if seed is None else seed, 0x57A27])
        # fault injection (can_bridge.faults): hook(i, drive, per mille) -> per mille the motor
        # makes; it may change what the drive reports (drive.applied, internal limit) or fault it
        self.drive_hook: Optional[Callable[[int, _DriveIO, int], int]] = None
        self.faults = None     # the FaultLayer installed on this node, if any
        self.step_callbacks: list[Callable[[PlantStep], None]] = [on_step] if on_step else []
        self._lock = threading.RLock()
        self._owns_plant = plant is None
        if plant is None:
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
        self._sync_armed = False    # the first SYNC since enabling has come
        self._last_sync = 0.0       # time.monotonic() of the last SYNC
        self._last_hb: Optional[float] = None   # of the master's last heartbeat
        self._wd_at = math.inf      # earliest watchdog deadline (monotonic)
        self._emcy_queue: list[tuple[int, int, int, bytes]] = []
        self._counter = 0           # of the last SYNC (a SYNC without one counts on from it)
        self._enc_frames: list = [None, None, None]   # the encoder frames of the last SYNC
        self._rpdo_index = {fid: i for i, fid in enumerate(codec.DRIVE_RPDO_IDS)}
        self._in_sender = False
        self.in_foreground = False    # serve_forever: the process is the plant (hil plant)
        self._pump_lock = threading.RLock()
        self._order = _ORDERS[self.answer_order]
        data_ids = codec.DRIVE_RPDO_IDS + (codec.MASTER_HEARTBEAT_ID,)
        self._data_bus = None
        paced = canbus.parse_spec(bus).is_socketcan if isinstance(bus, str) else bus.is_socketcan
        hot_ids = (codec.SYNC_ID,) + (() if paced else data_ids)
        svc_ids = ((codec.NMT_ID,)   # every node has an SDO server
                   + tuple(codec.SDO_RX_BASE + n for n in codec.ALL_NODES))
        try:
            # 1 MiB receive buffers: a stand-in that is not scheduled for a while (the UML
            # guest pauses for 0.3 s) answers its queued SYNCs late instead of losing them
            super().__init__(bus, hot_ids, svc_ids, on_frame, rcvbuf=RCVBUF)
            if paced:   # wakes for SYNC only (see the module docstring)
                self._data_bus = canbus.open_bus(self.spec, data_ids, rcvbuf=RCVBUF)
                data = make_port(self._data_bus)
                if isinstance(self.port, SocketcanPort) and isinstance(data, SocketcanPort):
                    self.port = PacedPort(self.port, data, on_frame)
        except BaseException:
            if self._data_bus is not None:
                self._data_bus.shutdown()
            if self._owns_plant:
                self.plant.close()
            raise

    # ------------------------------------------------------------------ canopen service side
    def _setup_canopen(self) -> None:
        net = self.network
        self.local: dict[int, Any] = {}
        for n in codec.ALL_NODES:
            self.local[n] = net.create_node(
                n, objects.build(objects.device(n).entries, self.heartbeat_ms, n))
        for n, node in self.local.items():
            self._serve(n, node)
        net.subscribe(codec.NMT_ID, self._on_nmt)   # after the nodes' own NMT handlers
        for node in self.local.values():          # boot-up message, then pre-operational,
            node.nmt.send_command(codec.NMT_RESET_NODE)        # all before the SDO servers
            node.nmt.send_command(codec.NMT_PRE_OPERATIONAL)   # answer (the controller
        net.connect()                                          # relies on that order)

    # ------------------------------------------------------------------ drive logic
    def _controlword(self, i: int, cw: int) -> None:
        d = self.drives[i]
        was_enabled = d.sm.state == State.OPERATION_ENABLED
        if d.sm.controlword(cw) == [15]:      # fault reset: CiA 301's "error reset" EMCY
            self._emcy_queue.append((codec.DRIVE_NODES[i], 0x0000, 0x00, b""))
        if d.sm.state != State.OPERATION_ENABLED:
            d.latched = d.pending = 0
            d.applied = 0
            d.armed = False
            d.consecutive_missed = 0
            if not any(x.sm.state == State.OPERATION_ENABLED for x in self.drives):
                self._sync_armed = False   # re-armed by the first SYNC after enabling
        elif not was_enabled:
            d.clear()
        self._arm_watchdogs()

    # ------------------------------------------------------------------ watchdogs
    def _sync_limit(self, d: _DriveIO) -> float:
        if d.cycle_us > 0:
            return self.sync_loss_cycles * d.cycle_us * 1e-6
        return self.sync_timeout

    def _arm_watchdogs(self) -> None:
        """Recompute the earliest deadline (call with the lock held, after any change)."""
        t = math.inf
        for d in self.drives:
            if d.sm.state != State.OPERATION_ENABLED:
                continue
            if self._sync_armed:
                t = min(t, self._last_sync + self._sync_limit(d))
            if d.hb_ms > 0 and d.hb_node == codec.MASTER_NODE and self._last_hb is not None:
                t = min(t, self._last_hb + d.hb_ms * 1e-3)
        self._wd_at = t

    def _on_master_heartbeat(self) -> None:
        with self._lock:
            self._last_hb = time.monotonic()
            self._arm_watchdogs()

    def _watchdog(self, now: float) -> None:
        with self._lock:
            for i, d in enumerate(self.drives):
                if d.sm.state != State.OPERATION_ENABLED:
                    continue
                if self._sync_armed and now >= self._last_sync + self._sync_limit(d):
                    self._fault(i, codec.EMCY_SYNC_TIMEOUT, "SYNC timeout")
                elif (d.hb_ms > 0 and d.hb_node == codec.MASTER_NODE and self._last_hb is not None
                      and now >= self._last_hb + d.hb_ms * 1e-3):
                    self._fault(i, codec.EMCY_HEARTBEAT, "master heartbeat lost")
            if not any(d.sm.state == State.OPERATION_ENABLED for d in self.drives):
                self._sync_armed = False
            self._arm_watchdogs()
        self._flush_emcy()

    def _fault(self, i: int, code: int, why: str, emcy: bool = True) -> None:
        d = self.drives[i]
        if d.sm.state == State.FAULT:
            return
        d.sm.fault(code)
        d.clear()
        self.stats["faults"] += 1
        self.errors.append(f"drive {codec.DRIVE_NODES[i]}: {why}")
        d.history.insert(0, code)           # 0x1003: newest at sub 1
        del d.history[objects.ERROR_HISTORY_DEPTH:]
        if emcy:   # False: a fault seen only in the statusword (fault injection)
            self._emcy_queue.append((codec.DRIVE_NODES[i], code, objects.error_register(code),
                                     why.encode()[:5]))

    def inject_fault(self, drive: int, code: int = codec.EMCY_INJECTED) -> None:
        """Fault drive `drive` (1..3) as if its hardware had failed (reliability tests)."""
        with self._lock:
            self._fault(codec.DRIVE_NODES.index(drive), code, "injected")
        self._flush_emcy()

    def _flush_emcy(self) -> None:
        while self._emcy_queue:
            node, code, reg, data = self._emcy_queue.pop(0)
            if self.nmt_state[node] == codec.NMT_STOPPED:
                continue                    # CiA 301: no EMCY in Stopped (0x1003 keeps it)
            try:
                self.local[node].emcy.send(code, reg, data)
                self.stats["emcy"] += 1
            except Exception as exc:   # the service bus may be gone at shutdown
                log.warning("EMCY of node %d not sent: %s", node, exc)

    # ------------------------------------------------------------------ bench services
    def reset(self, x0: Optional[Sequence[float]] = None) -> np.ndarray:
        """Bench reset: FMU back to x0 (given, else the bench x0, else the FMU's; off by the
        start error when one is set), setpoints cleared; the next SYNC samples it without
        stepping."""
        with self._lock:
            if x0 is not None:
                self.x0 = np.asarray(x0, dtype=float).reshape(6)
            self.x = np.asarray(self.plant.reset(self.x0), dtype=float)
            self._x_reset = self.x.copy()
            if self.start_error or self.start_velocity:
                off = np.concatenate([self._start_rng.uniform(-1, 1, 3) * self.start_error * codec.COUNT,
                                      self._start_rng.uniform(-1, 1, 3) * self.start_velocity])
                self.x = np.asarray(self.plant.reset(self._x_reset + off), dtype=float)
            for d in self.drives:
                d.latched = d.pending = d.applied = 0
                d.fresh = False
                d.consecutive_missed = 0
            self._fresh = True
            self._k = 0
            self._tau = (0.0, 0.0, 0.0)
            self.stats["resets"] += 1
            return self.x.copy()

    def mark_trial(self) -> None:
        """Bench: a trial starts where the arm is (no reset): the fault layer counts it."""
        with self._lock:
            if self.faults is not None:
                self.faults.new_trial(self.plant, reset=False)

    @property
    def applied_torque(self) -> tuple[float, float, float]:
        """The torques [N m] applied over the period that ended at the last SYNC."""
        return self._tau

    def add_step_callback(self, fn: Callable[[PlantStep], None]) -> None:
        self.step_callbacks.append(fn)

    def remove_step_callback(self, fn: Callable[[PlantStep], None]) -> None:
        self.step_callbacks.remove(fn)

    # ------------------------------------------------------------------ hot loop
    def _take_rpdos(self) -> None:
        """The synchronous RPDOs received since the last SYNC take effect (lock held)."""
        for i, d in enumerate(self.drives):
            rx = d.rx
            if rx is None:
                continue
            d.rx = None
            cw, target = rx
            if not d.sm.holds(cw):
                self._controlword(i, cw)
            if d.sm.state == State.OPERATION_ENABLED:
                d.latched = target
                d.fresh = True
                d.armed = True

    def _on_sync(self, counter: int) -> None:
        drives = self.drives
        with self._lock:
            self._take_rpdos()
            enabled = State.OPERATION_ENABLED
            self._sync_armed = (drives[0].sm.state == enabled or drives[1].sm.state == enabled
                                or drives[2].sm.state == enabled)
            self._last_sync = time.monotonic()
            ideal = self.setpoint_timing == SetpointTiming.IDEAL
            tau = [0.0, 0.0, 0.0]
            hook = self.drive_hook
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
                if hook is not None:
                    cmd = hook(i, d, cmd)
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
            xl = x.tolist()     # Python floats: the per-joint arithmetic below is scalar
            k = self._k
            # the answer, in answer_order (see the module docstring)
            nmt = self.nmt_state
            op = codec.NMT_OPERATIONAL
            enc = self._enc_frames = self.encoders.frames(k, xl, counter)
            slots: list = [None] * 9      # encoders 0-2, truth 3-5, drives 6-8
            for i, n in enumerate(codec.ENCODER_NODES):
                if nmt[n] == op and enc[i] is not None:
                    slots[i] = (codec.ENCODER_IDS[i], enc[i])
            if self.truth_stream and nmt[codec.BENCH_NODE] == op:
                for i in range(3):
                    slots[3 + i] = (codec.TRUTH_IDS[i], codec.encode_truth(xl[i], xl[3 + i]))
            for i, n in enumerate(codec.DRIVE_NODES):
                d = drives[i]
                if nmt[n] == op and d.tpdo.valid:
                    slots[6 + i] = (codec.DRIVE_TPDO_IDS[i],
                                    codec.encode_tpdo(d.sm.statusword(), d.applied))
            frames = [slots[i] for i in self._order if slots[i] is not None]
            self._arm_watchdogs()
            callbacks = self.step_callbacks
            step = PlantStep(k, counter, self.plant.time, x.copy(), self._tau) if callbacks else None
        self.port.send_many(frames)
        self.stats["tx"] += len(frames)
        for cb in callbacks:
            cb(step)
        if self._emcy_queue:
            self._flush_emcy()

    def _on_rpdo(self, i: int, data: bytes) -> None:
        if len(data) != 4:
            self._bad(f"RPDO1 of drive {i + 1}: {len(data)} data bytes, expected 4")
            return
        with self._lock:
            d = self.drives[i]
            if self.nmt_state[codec.DRIVE_NODES[i]] != codec.NMT_OPERATIONAL or not d.rpdo.valid:
                self.stats["rpdo_ignored"] += 1
                return
            d.rx = codec.decode_rpdo(data)    # synchronous: takes effect at the next SYNC
            d.rpdo_rx += 1
            self.stats["rpdo"] += 1

    def _bad(self, why: str) -> None:
        self.stats["bad_frames"] += 1
        if len(self.errors) < 100:
            self.errors.append(why)

    def _handle(self, fid: int, data: bytes) -> None:
        """One frame of the hot path (SYNC or RPDO1)."""
        if fid == codec.SYNC_ID:
            if len(data) == 1:
                self._counter = data[0]
            elif not data:          # CiA 301 SYNC without a counter: count on
                self._counter = self._counter % codec.SYNC_COUNTER_MAX + 1
            else:
                self._bad(f"SYNC: {len(data)} data bytes, expected 0 or 1")
                return
            self._on_sync(self._counter)
        elif fid in self._rpdo_index:
            self._on_rpdo(self._rpdo_index[fid], data)
        elif fid == codec.MASTER_HEARTBEAT_ID:
            self._on_master_heartbeat()
        elif fid == canbus.ERROR_FRAME:
            self.stats["error_frames"] += 1
        else:
            self._bad(f"CAN frame 0x{fid:03X}: not consumed by the plant")

    def _pump(self) -> None:
        """Handle everything queued on the hot path, in the calling thread (in-sender
        delivery, see start)."""
        if self._stop.is_set():
            return      # a stopped (killed) plant answers nothing
        with self._pump_lock:
            recv = self.port.recv
            while True:
                r = recv(0.0)
                if r is None:
                    return
                self._handle(*r)

    def _loop(self) -> None:
        recv = self.port.recv
        now = time.monotonic
        in_sender = self._in_sender
        sync_id = codec.SYNC_ID
        tmo = 0.0
        unclocked = 0    # frames handled since the clock was last read
        try:
            while not self._stop.is_set():
                if in_sender:    # frames are handled by their senders: only the watchdogs
                    t = now()
                    if t < self._wd_at:
                        self._stop.wait(min(_POLL, self._wd_at - t))
                        continue
                    with self._pump_lock:   # what is queued first, as below
                        self._pump()
                        if now() >= self._wd_at:
                            self._watchdog(now())
                    continue
                r = recv(tmo)
                if r is not None:
                    self._handle(*r)
                    if r[0] != sync_id:
                        unclocked += 1
                        if unclocked < 8:   # more may be queued: no clock read for each
                            continue
                        t = now()
                    else:
                        t = self._last_sync      # read by the SYNC's handler
                else:
                    t = now()
                unclocked = 0
                if t >= self._wd_at:
                    # past a deadline: first what is queued (this thread may have been off
                    # the CPU while SYNC arrived); only an empty queue is a loss
                    r = recv(0.0)
                    if r is None:
                        self._watchdog(now())
                    else:
                        self._handle(*r)
                    tmo = 0.0
                    continue
                # power-of-two fractions of _POLL: the socket's timeout rarely changes
                left, tmo = self._wd_at - t, _POLL
                while tmo > left and tmo > 1e-4:
                    tmo *= 0.5
        except Exception as exc:   # never die silently: record, make the drives safe
            log.exception("plant node loop failed")
            self.errors.append(f"plant loop failed: {type(exc).__name__}: {exc}")
            with self._lock:
                for i in range(3):
                    self._fault(i, codec.EMCY_INJECTED, "plant error")
            self._flush_emcy()
            raise

    # ------------------------------------------------------------------ lifetime
    def start(self, in_sender: bool = False) -> "PlantNode":
        """Run the hot loop in a daemon thread (in-process use). `in_sender` (virtual bus
        only; lockstep): SYNC and RPDO1 frames are handled in the thread that sends them,
        so a lockstep step costs no thread hand-over; the thread keeps the watchdogs."""
        if self._thread is not None:
            raise RuntimeError("plant node already started")
        if in_sender:
            if not isinstance(self._hot_bus, canbus.VirtualBus):
                raise UserError(f"plant on {self.spec.text}: in-sender delivery needs the virtual bus")
            self._in_sender = True
            self._hot_bus.deliver_in_sender(self._pump)
        self._thread = threading.Thread(target=self._loop, name="plant-node", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        """Run the hot loop in this thread until stop() (e.g. from a signal handler)."""
        self.in_foreground = True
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
        self._close_buses()
        if self._data_bus is not None:
            self._data_bus.shutdown()
        if self._owns_plant:
            self.plant.close()

    def snapshot_stats(self) -> dict:
        with self._lock:
            out = dict(self.stats)
            out["rpdo_per_drive"] = [d.rpdo_rx for d in self.drives]
            out["missed_setpoints"] = [d.missed for d in self.drives]
            out["states"] = [d.sm.state.name for d in self.drives]
            out["k"] = self._k
            return out
