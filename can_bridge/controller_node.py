"""The controller's end of the wire: drive start-up, SYNC, decode, state estimate, torques.

    with ControllerNode("virtual", period=1e-3) as ctl:     # or "socketcan:vcan0", ...
        ctl.connect()                       # nodes present, NMT start, SDO 0x6060 = 10
        ctl.reset_plant(x0)                 # bench only: the FMU back to x0
        rec = ctl.run(policy, n_steps)      # enable, n_steps + 1 SYNCs, disable
        rec.x, rec.u, rec.miss, ...         # arrays (see RunRecord)

One run (`run(policy, n_steps)`): the drives are enabled (CiA 402 sequence over SDO with
statusword checks), then for j = 0..n_steps:

    SYNC j  ->  the plant answers with encoders (+ bench truth) + drive TPDOs
            ->  decode, unwrap, estimate x_j
            ->  u_j = policy(j, x_j)   (not for j = n_steps: that SYNC only measures x_N)
            ->  clamp to the box, encode, send RPDO1 of each drive

so a run puts n_steps + 1 SYNCs and 3 n_steps setpoints on the bus. Afterwards the
drives are shut down (zero torque). Any exception, Ctrl-C, a policy exception or a
non-finite output, a missing / invalid / stale-only encoder reading (beyond
`max_bad_readings`), a drive fault or a drive leaving Operation enabled puts the drives
in the safe state (RPDO controlword 0x0000 "disable voltage" with zero torque, then the
same over SDO) and is recorded in the returned RunRecord (`aborted`, `abort_reason`);
policy and measurement problems return the record, anything else is re-raised.

Timing (`timing`):

  lockstep  the next SYNC leaves as soon as the step's setpoints are sent (they precede it
            on the same socket, so the plant has them when the SYNC arrives);
            deterministic; a plant that does not answer within `measure_timeout` aborts.
  realtime  SYNC j leaves at t0 + j T on the monotonic clock (sleep, then spin the last
            `spin` s). The answer to SYNC j is awaited until the deadline t0 + (j+1) T; a
            policy that returns after the deadline is a deadline miss: the next SYNC goes
            out first and the late setpoints after it (so they miss their cycle; the
            drive holds its previous setpoint). A missing measurement at the deadline is a
            miss too (no policy call); `max_missed` consecutive misses abort. The SYNC
            producer shares this thread: an overrun delays the next SYNC (recorded in
            t_sync / period_error); the schedule itself never slips, late SYNC slots are
            sent back to back until it is caught up.

Sensing (`sensing`):

  encoders  (default) AS5045 counts, unwrapped (Unwrapper, hint = x0_hint), velocity from
            the configured estimator (`can_bridge.estimator`, default alpha-beta 50 Hz).
  ideal     the FMU's exact q, qd from the bench truth frames (float32; bench only: a real
            robot has no such frames). Encoder readings are still decoded and recorded.

Which SYNC a frame answers: encoder frames carry the counter (a mismatch is a stale
reading: counted, ignored); bench truth and drive frames have none and are accepted only
after a fresh encoder frame of the same burst; the plant sends encoders, truth, drives in
that order, so the drives' frames close a burst and a lost encoder reading is detected
without waiting for a timeout. Lockstep relies on in-order transmission from one socket
(SYNC after the setpoints), which SocketCAN and python-can's sequential send give.

Frames that are not what the bus description says (unknown ID, wrong length, error
frames) are counted in `RunRecord.frames_rx` (and the first ones described in `errors`)
and never used; `on_frame(msg, direction)` sees every frame of both the hot path and the
service (SDO/NMT/heartbeat/EMCY) path, with timestamps.

Bench services (simulator only, node 0x20): `reset_plant(x0)` (SDO; the real robot's
equivalent is a homing move), `configure_bench(truth_stream=, setpoint_timing=)`.
Ground truth is not this class's business: `plant_node.TruthRecorder` (in-process) or
`plant_node.TruthListener` (other process) collect it beside the run.
"""
from __future__ import annotations

import logging
import math
import struct
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Sequence

import numpy as np

from can_bridge import bus as canbus
from can_bridge import codec
from can_bridge.cia402 import (CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION, CW_FAULT_RESET,
                               CW_SHUTDOWN, CW_SWITCH_ON, MODE_CST, State,
                               state_from_statusword)
from can_bridge.estimator import Unwrapper, make_estimator
from plants.errors import UserError
from plants.params import TORQUE_LIMIT

log = logging.getLogger(__name__)

TIMINGS = ("lockstep", "realtime")
MISS_REASONS = ("", "no complete answer by the deadline", "answer complete after the deadline",
                "policy returned after the deadline", "setpoints sent after the deadline",
                "bench truth missing at the deadline")
SENSINGS = ("encoders", "ideal")
Policy = Callable[[int, np.ndarray], Any]


class DriveError(UserError):
    """A node that does not answer or refuses the start-up sequence."""


@dataclass
class RunRecord:
    """Everything one run measured. j indexes SYNCs (0..n_steps), arrays of setpoints
    have n_steps rows. Times are time.perf_counter() seconds (monotonic)."""

    n_steps: int
    period: float
    timing: str
    sensing: str
    estimator: str
    x: np.ndarray              # (n+1, 6) state estimate per SYNC (NaN where not measured)
    q_meas: np.ndarray         # (n+1, 3) unwrapped measured angles [rad]
    enc_raw: np.ndarray        # (n+1, 3) AS5045 counts (-1: no reading)
    enc_status: np.ndarray     # (n+1, 3) status bits (codec.OCF.. | codec.PARITY_ERROR)
    enc_valid: np.ndarray      # (n+1, 3) bool
    statusword: np.ndarray     # (n+1, 3) uint16 (0: no TPDO)
    torque_actual: np.ndarray  # (n+1, 3) N m, as the drives report it
    truth_x: Optional[np.ndarray]  # (n+1, 6) bench truth (only with sensing="ideal")
    u_policy: np.ndarray       # (n, 3) what the policy returned
    u: np.ndarray              # (n, 3) sent: clamped to the box and quantised [N m]
    clamped: np.ndarray        # (n, 3) bool
    t_sync: np.ndarray         # (n+1,) SYNC j sent
    t_meas: np.ndarray         # (n+1,) answer to SYNC j complete (NaN: never)
    t_sent: np.ndarray         # (n,) setpoints of step j sent (NaN: not sent)
    compute: np.ndarray        # (n,) policy wall time [s]
    slack: np.ndarray          # (n,) deadline - t_sent [s] (realtime; lockstep: NaN)
    miss: np.ndarray           # (n,) bool, deadline missed (realtime)
    miss_reason: np.ndarray    # (n,) uint8 index into MISS_REASONS (0: no miss)
    measured: np.ndarray       # (n+1,) bool, a complete valid answer arrived
    frames_tx: dict = field(default_factory=dict)
    frames_rx: dict = field(default_factory=dict)
    errors: list = field(default_factory=list)
    emcy: list = field(default_factory=list)
    aborted: bool = False
    abort_reason: str = ""
    exception: Optional[BaseException] = None
    steps_done: int = 0        # setpoints computed and sent (late ones included)
    t0: float = math.nan       # scheduled time of SYNC 0 (realtime; lockstep: when it left)

    @classmethod
    def allocate(cls, n: int, period: float, timing: str, sensing: str, estimator: str):
        m = n + 1
        nan = math.nan
        return cls(n, period, timing, sensing, estimator,
                   x=np.full((m, 6), nan), q_meas=np.full((m, 3), nan),
                   enc_raw=np.full((m, 3), -1, dtype=np.int16),
                   enc_status=np.zeros((m, 3), dtype=np.uint8),
                   enc_valid=np.zeros((m, 3), dtype=bool),
                   statusword=np.zeros((m, 3), dtype=np.uint16),
                   torque_actual=np.full((m, 3), nan),
                   truth_x=np.full((m, 6), nan) if sensing == "ideal" else None,
                   u_policy=np.full((n, 3), nan), u=np.full((n, 3), nan),
                   clamped=np.zeros((n, 3), dtype=bool),
                   t_sync=np.full(m, nan), t_meas=np.full(m, nan), t_sent=np.full(n, nan),
                   compute=np.full(n, nan), slack=np.full(n, nan),
                   miss=np.zeros(n, dtype=bool), miss_reason=np.zeros(n, dtype=np.uint8),
                   measured=np.zeros(m, dtype=bool))

    @property
    def ok(self) -> bool:
        return not self.aborted

    @property
    def period_error(self) -> np.ndarray:
        """SYNC interval minus the period [s], (n,) (NaN after an abort)."""
        return np.diff(self.t_sync) - self.period

    @property
    def sync_lateness(self) -> np.ndarray:
        """SYNC j sent minus scheduled t0 + j T [s], (n+1,) (realtime)."""
        return self.t_sync - (self.t0 + np.arange(len(self.t_sync)) * self.period)

    def summary(self) -> dict:
        pe = np.abs(self.period_error[np.isfinite(self.period_error)])
        comp = self.compute[np.isfinite(self.compute)]
        out = {"steps": self.n_steps, "steps_done": self.steps_done, "timing": self.timing,
               "sensing": self.sensing, "aborted": self.aborted,
               "abort_reason": self.abort_reason, "misses": int(self.miss.sum()),
               "miss_reasons": {MISS_REASONS[r]: int(c) for r, c in
                                zip(*np.unique(self.miss_reason[self.miss], return_counts=True))},
               "frames_tx": dict(self.frames_tx), "frames_rx": dict(self.frames_rx),
               "clamped": int(self.clamped.any(axis=1).sum())}
        if len(pe) and self.timing == "realtime":
            out["sync_period_error_us"] = {k: float(np.percentile(pe, p) * 1e6)
                                           for k, p in (("p50", 50), ("p99", 99))}
            out["sync_period_error_us"]["max"] = float(pe.max() * 1e6)
        if len(comp):
            out["compute_us_p50"] = float(np.median(comp) * 1e6)
        wall = self.t_sync[np.isfinite(self.t_sync)]
        if len(wall) > 1:
            out["steps_per_s"] = float((len(wall) - 1) / (wall[-1] - wall[0]))
        return out


class _Abort(Exception):
    pass


class ControllerNode:
    """The controller's end (see the module docstring). `bus` is a spec for
    `can_bridge.bus.open_bus` ("virtual", "socketcan:vcan0", "pcan:PCAN_USBBUS1", ...)."""

    def __init__(self, bus: str = "virtual", *, period: float = 1e-3, timing: str = "lockstep",
                 sensing: str = "encoders", estimator: str = "alpha-beta",
                 bandwidth: float = 50.0, position: str = "measured",
                 encoder_offsets: Optional[Sequence[float]] = None,
                 measure_timeout: float = 1.0, sdo_timeout: float = 0.5,
                 max_bad_readings: int = 0, max_missed: int = 20, spin: float = 2e-4,
                 on_frame: Optional[canbus.FrameHook] = None) -> None:
        if timing not in TIMINGS:
            raise UserError(f"timing {timing!r}: expected one of {', '.join(TIMINGS)}")
        if sensing not in SENSINGS:
            raise UserError(f"sensing {sensing!r}: expected one of {', '.join(SENSINGS)}")
        if not (period > 0 and math.isfinite(period)):
            raise UserError(f"period {period!r}: expected a positive number of seconds")
        try:
            make_estimator(estimator, period, bandwidth, position)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        self.spec = canbus.parse_spec(bus) if isinstance(bus, str) else bus
        self.period = float(period)
        self.timing = timing
        self.sensing = sensing
        self.estimator_name = estimator
        self.bandwidth = float(bandwidth)
        self.position = position
        self.encoder_offsets = list(encoder_offsets) if encoder_offsets is not None else None
        self.measure_timeout = float(measure_timeout)
        self.sdo_timeout = float(sdo_timeout)
        self.max_bad_readings = int(max_bad_readings)
        self.max_missed = int(max_missed)
        self.spin = float(spin)
        self._on_frame = on_frame
        self.has_bench = False
        self.connected = False
        self.enabled = False
        self.emcy: list[tuple[int, int, int, float]] = []   # (node, code, register, time)
        self._booted: set[int] = set()   # nodes that sent a boot-up message since connect()
        hot = codec.ENCODER_IDS + codec.DRIVE_TPDO_IDS + codec.TRUTH_IDS
        svc = (tuple(codec.SDO_TX_BASE + n for n in codec.SDO_NODES) + codec.EMCY_IDS
               + codec.HEARTBEAT_IDS)
        self._hot_bus = canbus.open_bus(self.spec, hot, rcvbuf=1 << 20)
        try:
            self.port = canbus.make_port(self._hot_bus, on_frame)
            self._svc_bus = canbus.open_bus(self.spec, svc)
            self._frame_hook_svc(on_frame)
            self._setup_canopen()
        except BaseException:
            self._hot_bus.shutdown()
            raise
        self._closed = False

    # ------------------------------------------------------------------ hooks
    @property
    def on_frame(self) -> Optional[canbus.FrameHook]:
        return self._on_frame

    @on_frame.setter
    def on_frame(self, hook: Optional[canbus.FrameHook]) -> None:
        self._on_frame = hook
        self.port.on_frame = hook

    def _frame_hook_svc(self, hook) -> None:
        send = self._svc_bus.send
        outer = self

        def hooked(msg, timeout=None):
            send(msg, timeout)
            h = outer._on_frame
            if h is not None:
                import can
                h(can.Message(timestamp=time.time(), arbitration_id=msg.arbitration_id,
                              data=bytes(msg.data), is_extended_id=False, is_rx=False), "tx")

        self._svc_bus.send = hooked

    # ------------------------------------------------------------------ service path
    def _setup_canopen(self) -> None:
        import canopen

        net = canopen.Network(self._svc_bus)
        net.NOTIFIER_CYCLE = 0.1   # service-thread poll: bounds the shutdown time
        outer = self

        class _Rx:
            def on_message_received(self, msg):
                h = outer._on_frame
                if h is not None:
                    h(msg, "rx")

            def on_error(self, exc):
                pass

            def stop(self):
                pass

            def __call__(self, msg):
                self.on_message_received(msg)

        net.listeners.append(_Rx())
        self.network = net
        self.nodes: dict[int, Any] = {}
        for n in codec.ALL_NODES:
            node = canopen.RemoteNode(n, canopen.ObjectDictionary())
            node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout
            node.sdo.MAX_RETRIES = 1   # = one attempt (0 would retry for ever)
            net.add_node(node)
            node.emcy.add_callback(self._make_emcy(n))
            node.nmt.add_heartbeat_callback(self._make_heartbeat(n))
            self.nodes[n] = node
        net.connect()

    def _make_heartbeat(self, n: int):
        def on_heartbeat(state: int) -> None:
            if state == codec.NMT_BOOTUP:
                self._booted.add(n)
        return on_heartbeat

    def _make_emcy(self, n: int):
        def on_emcy(err):
            self.emcy.append((n, err.code, err.register, err.timestamp))
        return on_emcy

    def _sdo_read(self, node: int, index: int, sub: int = 0, timeout: Optional[float] = None,
                  fmt: str = "<H") -> Any:
        from canopen.sdo import SdoAbortedError, SdoCommunicationError

        sdo = self.nodes[node].sdo
        if timeout is not None:
            sdo.RESPONSE_TIMEOUT = timeout
        try:
            data = sdo.upload(index, sub)
        except SdoAbortedError as exc:
            raise DriveError(f"node 0x{node:02X}: SDO read 0x{index:04X}:{sub} aborted "
                             f"(0x{exc.code:08X})") from None
        except SdoCommunicationError as exc:
            raise DriveError(f"node 0x{node:02X} did not answer SDO read 0x{index:04X} "
                             f"within {sdo.RESPONSE_TIMEOUT:.2g} s ({exc})") from None
        finally:
            sdo.RESPONSE_TIMEOUT = self.sdo_timeout
        if fmt is None:
            return bytes(data)
        return struct.unpack(fmt, bytes(data)[:struct.calcsize(fmt)])[0]

    def _sdo_write(self, node: int, index: int, data: bytes, sub: int = 0) -> None:
        from canopen.sdo import SdoAbortedError, SdoCommunicationError

        try:
            self.nodes[node].sdo.download(index, sub, data)
        except SdoAbortedError as exc:
            raise DriveError(f"node 0x{node:02X}: SDO write 0x{index:04X}:{sub} refused "
                             f"(abort 0x{exc.code:08X})") from None
        except SdoCommunicationError as exc:
            raise DriveError(f"node 0x{node:02X} did not answer SDO write 0x{index:04X} "
                             f"within {self.sdo_timeout:.2g} s ({exc})") from None

    def connect(self, timeout: float = 5.0, bench: Optional[bool] = None) -> None:
        """Find the drives (SDO), the encoders (heartbeat) and the bench node, start them
        (NMT), select mode 10 and limit max torque 0x6072 to the box. `timeout` covers a
        plant that is still starting. `bench`: True requires the bench node, False skips
        it (real robot), None uses it if it answers."""
        deadline = time.monotonic() + timeout
        sdo_log = logging.getLogger("canopen.sdo.client")
        level = sdo_log.level
        sdo_log.setLevel(logging.CRITICAL)   # unanswered polls while the plant starts
        try:
            for n in codec.DRIVE_NODES:
                while True:
                    try:
                        self._sdo_read(n, 0x1000, fmt="<I", timeout=0.2)
                        break
                    except DriveError:
                        if time.monotonic() > deadline:
                            raise DriveError(
                                f"drive {n} (node {n}) did not answer within {timeout:g} s on "
                                f"{self.spec.text}: is the plant (hil plant) running?") from None
            if bench is not False:
                try:
                    self._sdo_read(codec.BENCH_NODE, 0x1000, fmt="<I", timeout=0.3)
                    self.has_bench = True
                except DriveError:
                    if bench:
                        raise DriveError(f"bench node 0x{codec.BENCH_NODE:02X} did not answer: "
                                         "no simulator on this bus?") from None
                    self.has_bench = False
        finally:
            sdo_log.setLevel(level)
        for j, n in enumerate(codec.ENCODER_NODES):
            nmt = self.nodes[n].nmt
            while nmt.timestamp is None:
                if time.monotonic() > deadline:
                    raise DriveError(f"encoder node 0x{n:02X} (joint {j + 1}) sends no heartbeat")
                time.sleep(0.01)
        # every boot-up message of the plant's start has arrived: they precede the SDO
        # answers above on the same socket; from here on a boot-up means a reset
        self._booted.clear()
        for n in codec.ALL_NODES if self.has_bench else codec.DRIVE_NODES + codec.ENCODER_NODES:
            self.nodes[n].nmt.state = "OPERATIONAL"     # NMT start, per node
        for i, n in enumerate(codec.DRIVE_NODES):
            rated = self._sdo_read(n, 0x6076, fmt="<I")
            if rated != codec.RATED_TORQUE_MNM:
                raise DriveError(f"drive {n}: motor rated torque 0x6076 = {rated} mN.m, the bus "
                                 f"is scaled for {codec.RATED_TORQUE_MNM} mN.m (codec.RATED_TORQUE_MNM)")
            self._sdo_write(n, 0x6072, struct.pack("<H", codec.TORQUE_LIMIT_PERMILLE))
            self._sdo_write(n, 0x6060, struct.pack("<b", MODE_CST))
            mode = self._sdo_read(n, 0x6061, fmt="<b")
            if mode != MODE_CST:
                raise DriveError(f"drive {n}: mode of operation display 0x6061 = {mode}, expected "
                                 f"{MODE_CST} (cyclic synchronous torque)")
        if self.has_bench:
            period = self._sdo_read(codec.BENCH_NODE, 0x2007, fmt="<d")
            if abs(period - self.period) > 1e-12 * max(1.0, self.period):
                raise DriveError(f"the plant steps {period:g} s per SYNC, the controller runs at "
                                 f"{self.period:g} s: start both with the same period")
            if self.sensing == "ideal":
                self.configure_bench(truth_stream=True)
                self._truth_on = True      # turned off again by close()
        elif self.sensing == "ideal":
            raise DriveError("sensing='ideal' needs the bench node (simulator only)")
        self.connected = True

    def configure_bench(self, *, truth_stream: Optional[bool] = None,
                        setpoint_timing: Optional[str] = None) -> None:
        """Bench-only settings of the stand-in plant (SDO to node 0x20)."""
        self._need_bench("configure_bench")
        if truth_stream is not None:
            self._sdo_write(codec.BENCH_NODE, 0x2002, bytes((int(bool(truth_stream)),)))
        if setpoint_timing is not None:
            from can_bridge.plant_node import SETPOINT_TIMINGS
            if setpoint_timing not in SETPOINT_TIMINGS:
                raise UserError(f"setpoint timing {setpoint_timing!r}: expected one of "
                                + ", ".join(SETPOINT_TIMINGS))
            self._sdo_write(codec.BENCH_NODE, 0x2003,
                            bytes((SETPOINT_TIMINGS.index(setpoint_timing),)))

    def reset_plant(self, x0: Optional[Sequence[float]] = None) -> None:
        """Bench only: put the FMU back to x0 (default: the plant's x0). The SDO response
        to 0x2000 comes after the reset. On the real robot this is a homing move."""
        self._need_bench("reset_plant")
        if x0 is not None:
            x = np.asarray(x0, dtype=float).reshape(6)
            if not np.all(np.isfinite(x)):
                raise UserError(f"x0 must be finite, got {x.tolist()}")
            self._sdo_write(codec.BENCH_NODE, 0x2001, struct.pack("<6d", *x))
        self._sdo_write(codec.BENCH_NODE, 0x2000, b"\x01")

    def _need_bench(self, what: str) -> None:
        if not self.connected and not self.has_bench:
            raise UserError(f"{what}: connect() first")
        if not self.has_bench:
            raise UserError(f"{what}: no bench node on {self.spec.text} (a real robot): "
                            "home the arm instead")

    # ------------------------------------------------------------------ drive enable/disable
    def drive_states(self) -> list[State]:
        return [state_from_statusword(self._sdo_read(n, 0x6041)) for n in codec.DRIVE_NODES]

    def _command(self, n: int, cw: int, want: State, timeout: float) -> None:
        self._sdo_write(n, 0x6040, struct.pack("<H", cw))
        deadline = time.monotonic() + timeout
        while True:
            sw = self._sdo_read(n, 0x6041)
            st = state_from_statusword(sw)
            if st == want:
                return
            if time.monotonic() > deadline:
                raise DriveError(f"drive {n}: controlword 0x{cw:04X} left it in {st.name} "
                                 f"(statusword 0x{sw:04X}), expected {want.name}")
            time.sleep(0.001)

    def enable(self, timeout: float = 1.0) -> None:
        """CiA 402 start-up of every drive: fault reset if needed, Shutdown -> Ready to
        switch on, Switch on -> Switched on, Enable operation -> Operation enabled."""
        if not self.connected:
            raise UserError("enable: connect() first")
        rebooted = sorted(self._booted & set(codec.DRIVE_NODES + codec.ENCODER_NODES))
        if rebooted:   # a boot-up message since connect(): the node is pre-operational again
            raise DriveError(f"node 0x{rebooted[0]:02X} rebooted (boot-up message) since "
                             "connect(): connect() again")
        for n in codec.DRIVE_NODES:
            mode = self._sdo_read(n, 0x6061, fmt="<b")
            if mode != MODE_CST:
                raise DriveError(f"drive {n}: mode of operation display 0x6061 = {mode}, expected "
                                 f"{MODE_CST}: connect() again")
        for n in codec.DRIVE_NODES:
            st = state_from_statusword(self._sdo_read(n, 0x6041))
            if st in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                self._sdo_write(n, 0x6040, struct.pack("<H", CW_DISABLE_VOLTAGE))
                self._command(n, CW_FAULT_RESET, State.SWITCH_ON_DISABLED, timeout)
            if st == State.OPERATION_ENABLED:
                continue
            self._command(n, CW_SHUTDOWN, State.READY_TO_SWITCH_ON, timeout)
            self._command(n, CW_SWITCH_ON, State.SWITCHED_ON, timeout)
            self._command(n, CW_ENABLE_OPERATION, State.OPERATION_ENABLED, timeout)
        self.enabled = True

    def disable(self, safe: bool = False, verify: bool = True) -> list[str]:
        """Zero torque at once (RPDO1 to every drive), then the same over SDO.
        safe=False: Shutdown (-> Ready to switch on); safe=True: Disable voltage (-> Switch
        on disabled). Never raises; returns the problems met."""
        cw = CW_DISABLE_VOLTAGE if safe else CW_SHUTDOWN
        problems = []
        frame = codec.encode_rpdo(cw, 0)
        for fid in codec.DRIVE_RPDO_IDS:
            try:
                self.port.send(fid, frame)
            except Exception as exc:
                problems.append(f"disable RPDO 0x{fid:03X}: {exc}")
        self.enabled = False
        if verify:
            for n in codec.DRIVE_NODES:
                try:
                    self._sdo_write(n, 0x6040, struct.pack("<H", cw))
                except Exception as exc:
                    problems.append(str(exc))
        return problems

    # ------------------------------------------------------------------ the run
    def run(self, policy: Policy, n_steps: int, *, x0_hint: Optional[Sequence[float]] = None,
            timing: Optional[str] = None, enable: bool = True) -> RunRecord:
        """One trial of n_steps setpoints (n_steps + 1 SYNCs); see the module docstring."""
        timing = timing or self.timing
        if timing not in TIMINGS:
            raise UserError(f"timing {timing!r}: expected one of {', '.join(TIMINGS)}")
        if not isinstance(n_steps, (int, np.integer)) or n_steps < 0:
            raise UserError(f"n_steps {n_steps!r}: expected an integer >= 0")
        n_steps = int(n_steps)
        rec = RunRecord.allocate(n_steps, self.period, timing, self.sensing, self.estimator_name)
        est = make_estimator(self.estimator_name, self.period, self.bandwidth, self.position)
        unwrap = Unwrapper(3, self.encoder_offsets)
        hint = None
        if x0_hint is not None:
            hint = list(np.asarray(x0_hint, dtype=float).reshape(-1)[:3])
        unwrap.reset(hint)
        cnt = {"tx_sync": 0, "tx_rpdo": 0, "rx_encoder": 0, "rx_tpdo": 0, "rx_truth": 0,
               "rx_stale": 0, "rx_bad_id": 0, "rx_bad_length": 0, "rx_error_frames": 0,
               "invalid_readings": 0, "lost_readings": 0}

        port = self.port
        port.drain()
        emcy0 = len(self.emcy)
        try:
            if enable:
                self.enable()
            self._loop(policy, n_steps, timing, rec, est, unwrap, cnt)
        except _Abort as exc:
            rec.aborted, rec.abort_reason = True, str(exc)
            rec.errors.append(str(exc))
            rec.errors.extend(self.disable(safe=True))
        except BaseException as exc:    # Ctrl-C, bus errors, bugs: safe state, then raise
            rec.aborted, rec.abort_reason, rec.exception = True, f"{type(exc).__name__}: {exc}", exc
            rec.errors.extend(self.disable(safe=True))
            self._finish(rec, cnt, emcy0)
            raise
        else:
            rec.errors.extend(self.disable(safe=False))
        self._finish(rec, cnt, emcy0)
        return rec

    def _finish(self, rec: RunRecord, cnt: dict, emcy0: int) -> None:
        rec.frames_tx = {"sync": cnt["tx_sync"], "rpdo": cnt["tx_rpdo"], "total": self.port.tx}
        rec.frames_rx = {k[3:] if k.startswith("rx_") else k: v for k, v in cnt.items()
                         if not k.startswith("tx_")}
        rec.frames_rx["total"] = self.port.rx
        rec.emcy = list(self.emcy[emcy0:])
        for node, code, reg, _t in rec.emcy:
            rec.errors.append(f"EMCY node 0x{node:02X}: code 0x{code:04X}, register 0x{reg:02X}")

    def _loop(self, policy: Policy, n: int, timing: str, rec: RunRecord, est, unwrap,
              cnt: dict) -> None:
        port = self.port
        send, recv, send_many = port.send, port.recv, port.send_many
        now = time.perf_counter
        T = self.period
        realtime = timing == "realtime"
        ideal = self.sensing == "ideal"
        enc_ids = {fid: i for i, fid in enumerate(codec.ENCODER_IDS)}
        tpdo_ids = {fid: i for i, fid in enumerate(codec.DRIVE_TPDO_IDS)}
        truth_ids = {fid: i for i, fid in enumerate(codec.TRUTH_IDS)}
        rpdo_ids = codec.DRIVE_RPDO_IDS
        decode_encoder, decode_tpdo, decode_truth = (codec.decode_encoder, codec.decode_tpdo,
                                                     codec.decode_truth)

        def bad_length(j, fid, data):   # off the hot path: only for malformed frames
            cnt["rx_bad_length"] += 1
            if len(rec.errors) < 50:
                rec.errors.append(f"SYNC {j}: CAN frame 0x{fid:03X} with {len(data)} data bytes ignored")
        unit, lim = codec.TORQUE_UNIT, TORQUE_LIMIT
        cw_enable = CW_ENABLE_OPERATION
        max_bad = self.max_bad_readings
        bad_run = [0, 0, 0]
        missed_run = 0
        deferred: list[tuple[int, bytes]] = []
        outbox: list[tuple[int, bytes]] = []
        X, QM, ER, ES, EV = rec.x, rec.q_meas, rec.enc_raw, rec.enc_status, rec.enc_valid
        SW, TA, TX = rec.statusword, rec.torque_actual, rec.truth_x
        spin = self.spin
        lockstep_timeout = self.measure_timeout
        t0 = now() + (2 * T if realtime else 0.0)
        rec.t0 = t0
        for j in range(n + 1):
            c = j % codec.SYNC_COUNTER_MAX + 1
            if realtime:
                target = t0 + j * T
                t_sync = now()
                r = target - t_sync - spin
                if r > 0:
                    time.sleep(r)
                    t_sync = now()
                while t_sync < target:
                    t_sync = now()
            else:
                t_sync = now()
            if outbox:   # lockstep: this step's setpoints, then the SYNC, in one burst
                outbox.append((codec.SYNC_ID, bytes((c,))))
                send_many(outbox)
                cnt["tx_rpdo"] += len(outbox) - 1
                outbox = []
            else:
                send(codec.SYNC_ID, bytes((c,)))
            cnt["tx_sync"] += 1
            rec.t_sync[j] = t_sync
            if deferred:    # late setpoints of the previous step: after this SYNC
                send_many(deferred)
                cnt["tx_rpdo"] += len(deferred)
                rec.t_sent[j - 1] = now()
                deferred = []
            # ---- collect the answer to SYNC j
            deadline = t0 + (j + 1) * T if realtime else 0.0
            left = deadline - t_sync   # the clock is read again only on a receive timeout
            enc_mask = tpdo_mask = truth_mask = 0
            fresh = False     # an encoder frame answering this SYNC has arrived
            counts = [-1, -1, -1]
            valid = [False, False, False]
            truth = [math.nan] * 6
            complete = False
            while True:
                if realtime:
                    if left <= 0:
                        break
                    tmo = T   # power-of-two fractions of T: the socket timeout rarely changes
                    while tmo > left and tmo > T / 64:
                        tmo *= 0.5
                    r = recv(tmo)
                    if r is None:
                        left = deadline - now()
                        continue
                else:
                    r = recv(lockstep_timeout)
                    if r is None:
                        break
                fid, data = r
                i = enc_ids.get(fid)
                if i is not None:
                    if len(data) != 4:
                        bad_length(j, fid, data)
                        continue
                    e = decode_encoder(data)
                    if e.counter != c:
                        cnt["rx_stale"] += 1
                        continue
                    fresh = True
                    cnt["rx_encoder"] += 1
                    enc_mask |= 1 << i
                    counts[i] = e.angle
                    valid[i] = e.valid
                    ER[j, i] = e.angle
                    ES[j, i] = e.status
                    EV[j, i] = e.valid
                    continue
                i = tpdo_ids.get(fid)
                if i is not None:
                    if len(data) != 4:
                        bad_length(j, fid, data)
                        continue
                    if not fresh:   # drive frames close a burst: an older SYNC's
                        cnt["rx_stale"] += 1
                        continue
                    sw, ta = decode_tpdo(data)
                    cnt["rx_tpdo"] += 1
                    SW[j, i] = sw
                    TA[j, i] = ta * unit
                    tpdo_mask |= 1 << i
                    if tpdo_mask == 7:
                        complete = True
                        break
                    continue
                i = truth_ids.get(fid)
                if i is not None:
                    if len(data) != 8:
                        bad_length(j, fid, data)
                        continue
                    if not fresh:
                        cnt["rx_stale"] += 1
                        continue
                    truth[i], truth[3 + i] = decode_truth(data)
                    cnt["rx_truth"] += 1
                    truth_mask |= 1 << i
                    continue
                if fid == canbus.ERROR_FRAME:
                    cnt["rx_error_frames"] += 1
                else:
                    cnt["rx_bad_id"] += 1
                    if len(rec.errors) < 50:
                        rec.errors.append(f"SYNC {j}: unexpected CAN frame 0x{fid:03X} ignored")
            t_meas = now()
            # ---- judge the answer
            if not complete:
                missing = [f"drive {k + 1}" for k in range(3) if not tpdo_mask >> k & 1]
                missing += [f"encoder {k + 1}" for k in range(3) if not enc_mask >> k & 1]
                if not realtime:
                    raise _Abort(f"SYNC {j}: no complete answer within {lockstep_timeout:g} s "
                                 f"(missing: {', '.join(missing)})")
                missed_run += 1
                if j < n:
                    rec.miss[j], rec.miss_reason[j] = True, 1
                for k in range(3):      # the estimator still lives through this period
                    est.update(k, None)
                if missed_run > self.max_missed:
                    raise _Abort(f"SYNC {j}: {missed_run} consecutive periods without a complete "
                                 f"answer (missing: {', '.join(missing)})")
                continue
            missed_run = 0
            rec.t_meas[j] = t_meas
            for k in range(3):
                st = SW[j, k]
                if st & 0x6F != 0x27:   # not Operation enabled
                    if st & 0x08:
                        raise _Abort(f"SYNC {j}: drive {k + 1} in Fault (statusword 0x{st:04X})"
                                     + self._last_emcy(codec.DRIVE_NODES[k]))
                    raise _Abort(f"SYNC {j}: drive {k + 1} not in Operation enabled "
                                 f"(statusword 0x{st:04X})")
            for k in range(3):
                if not enc_mask >> k & 1:
                    cnt["lost_readings"] += 1
                    valid[k] = False
                elif not valid[k]:
                    cnt["invalid_readings"] += 1
            for k in range(3):
                if valid[k]:
                    bad_run[k] = 0
                    continue
                bad_run[k] += 1
                if not ideal and bad_run[k] > max_bad:
                    why = ("lost" if not enc_mask >> k & 1 else
                           f"invalid (status 0x{int(ES[j, k]):02X})")
                    raise _Abort(f"SYNC {j}: encoder {k + 1} reading {why}")
            # ---- state estimate
            qd = [0.0, 0.0, 0.0]
            q = [0.0, 0.0, 0.0]
            for k in range(3):
                z = unwrap.update(k, counts[k]) if valid[k] else None
                if z is not None:
                    QM[j, k] = z
                q[k], qd[k] = est.update(k, z)
            if ideal:
                if truth_mask != 7:
                    if realtime:
                        missed_run += 1
                        if j < n:
                            rec.miss[j], rec.miss_reason[j] = True, 5
                        continue
                    raise _Abort(f"SYNC {j}: bench truth frames missing (ideal sensing)")
                TX[j] = truth
                x = np.array(truth)
            else:
                x = np.array(q + qd)
            X[j] = x
            rec.measured[j] = True
            if j == n:
                break
            if realtime and t_meas >= deadline:
                rec.miss[j], rec.miss_reason[j] = True, 2
                continue
            # ---- policy
            t_c = t_meas
            try:
                u = policy(j, x)
            except Exception as exc:
                rec.exception = exc
                rec.errors.append(traceback.format_exc(limit=5))
                raise _Abort(f"step {j}: policy raised {type(exc).__name__}: {exc}") from None
            t_p = now()
            rec.compute[j] = t_p - t_c
            try:
                u0, u1, u2 = (float(v) for v in np.asarray(u, dtype=float).reshape(3))
            except (TypeError, ValueError):
                raise _Abort(f"step {j}: policy returned {u!r}, expected 3 torques") from None
            if not (math.isfinite(u0) and math.isfinite(u1) and math.isfinite(u2)):
                raise _Abort(f"step {j}: policy returned non-finite torques "
                             f"[{u0}, {u1}, {u2}]")
            rec.u_policy[j] = (u0, u1, u2)
            frames = []
            for k, uk in enumerate((u0, u1, u2)):
                if uk > lim:
                    uk, rec.clamped[j, k] = lim, True
                elif uk < -lim:
                    uk, rec.clamped[j, k] = -lim, True
                p = codec.torque_to_permille(uk)
                rec.u[j, k] = p * unit
                frames.append((rpdo_ids[k], codec.encode_rpdo(cw_enable, p)))
            if realtime and t_p >= deadline:
                rec.miss[j], rec.miss_reason[j] = True, 3
                deferred = frames
                rec.steps_done += 1
                continue
            rec.steps_done += 1
            if realtime:
                send_many(frames)
                cnt["tx_rpdo"] += 3
                t_s = now()
                rec.t_sent[j] = t_s
                rec.slack[j] = deadline - t_s
                if t_s > deadline:
                    rec.miss[j], rec.miss_reason[j] = True, 4
            else:   # sent with the next SYNC (same burst, setpoints first)
                outbox = frames
                rec.t_sent[j] = t_p
        if deferred:   # late setpoints after the last SYNC: never applied, not sent
            rec.errors.append("setpoints of the last step were late and not sent")

    def _last_emcy(self, node: int) -> str:
        time.sleep(0.01)   # the EMCY may still be on its way through the service path
        for n, code, reg, _t in reversed(self.emcy):
            if n == node:
                return f", EMCY 0x{code:04X}"
        return ""

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        if self.enabled:
            self.disable(safe=True)
        if getattr(self, "_truth_on", False):
            try:
                self._sdo_write(codec.BENCH_NODE, 0x2002, b"\x00")
            except Exception:
                pass
        try:
            self.network.disconnect()
        except Exception:
            pass
        self._hot_bus.shutdown()

    def __enter__(self) -> "ControllerNode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
