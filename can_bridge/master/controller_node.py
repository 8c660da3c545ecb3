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
policy and measurement problems return the record, anything else is re-raised. The loop
itself is `can_bridge.master.sync_loop`; the CiA 402 walk is `can_bridge.master.cia402_master`.

Timing (`timing`):

  lockstep  the next SYNC leaves as soon as the step's setpoints are sent (they precede it
            on the same socket, so the plant has them when the SYNC arrives);
            deterministic; a plant that does not answer within `measure_timeout` aborts.
  realtime  on SocketCAN (`sync` auto or kernel) the kernel's broadcast manager sends SYNC
            every period and each step is timed from its SYNC's kernel timestamp, its
            deadline one interval later (`can_bridge.master.kernel_sync`; the loop polls for
            SYNC while `spin` > 0). Elsewhere (or `sync` = loop) SYNC j leaves at t0 + j T
            on the monotonic clock (sleep, then spin the last `spin` s), the deadline of
            its answer is t0 + (j+1) T. Either way, a policy that returns after the
            deadline is a deadline miss: the next SYNC goes out first and the late
            setpoints after it (so they miss their cycle; the drive holds its previous
            setpoint). A missing measurement at the deadline is a miss too (no policy
            call); `max_missed` consecutive misses abort. The loop's
            own SYNC producer shares its thread: an overrun delays the next SYNC (recorded
            in t_sync / period_error); the schedule itself never slips, late SYNC slots are
            sent back to back until it is caught up. The kernel's does not wait for the
            loop: an overrun makes the steps it spans late (the drives' RPDO watchdog is
            what stops a stalled controller).

Sensing (`sensing`):

  encoders  (default) AS5045 counts, unwrapped (Unwrapper, hint = x0_hint), velocity from
            the configured estimator (`can_bridge.master.estimator`, default alpha-beta 50 Hz).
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
`truth.TruthTap` (other process, from the tapped truth frames) collect it beside the run.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import struct
import time
from typing import Any, Callable, Optional, Sequence

import numpy as np
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from can_bridge.master import cia402_master, conformance, kernel_sync

from can_bridge.wire import codec, od
from can_bridge.wire.bus import FrameHook
from can_bridge.device.cia402 import (CW_DISABLE_VOLTAGE, CW_ENABLE_OPERATION, CW_SHUTDOWN, MODE_CST,
                               State, state_from_statusword)
from can_bridge.master.cia402_master import DriveError
from can_bridge.master.estimator import Unwrapper, make_estimator
from can_bridge.wire.node import CanNode
from can_bridge.wire.ports import SocketcanPort
from can_bridge import host
from can_bridge.host import thread_scheduling
from can_bridge.wire.record import MissReason, RunRecord
from can_bridge.wire.settings import (EstimatorName, RxPath, Scheduling, Sensing, SetpointTiming,
                                 SyncSource, Timing)
from can_bridge.master.sync_loop import Abort, run_loop
from plants.errors import UserError

log = logging.getLogger(__name__)

Policy = Callable[[int, np.ndarray], Any]
__all__ = ["ControllerNode", "DriveError", "RunRecord", "Policy"]


def _enum(enum, value, what: str):
    try:
        return enum(value)
    except ValueError:
        raise UserError(f"{what} {value!r}: expected one of "
                        + ", ".join(e.value for e in enum)) from None


def _whose(rec: RunRecord, code: Optional[int], rpdo_timeout: int, period: float) -> str:
    """A drive's watchdog fault, explained from the run's own record: whose lateness starved
    it (the controller's misses, its SYNC's gaps) or that the controller was on time."""
    j = int(np.count_nonzero(np.isfinite(rec.t_sync))) - 1    # the step of the abort
    if code == codec.EMCY_RPDO_TIMEOUT:
        lo = max(0, j - rpdo_timeout - 2)
        missed = [k for k in range(lo, min(j, rec.n_steps)) if rec.miss[k]]
        if not missed:
            return (f": the controller sent a setpoint in every one of the {j - lo} periods before "
                    "it (lost on the wire, or the drive's watchdog is shorter than configured?)")
        reasons: dict[str, int] = {}
        for k in missed:
            r = MissReason(int(rec.miss_reason[k]))
            reasons[r.name.lower()] = reasons.get(r.name.lower(), 0) + 1
        mine = sum(1 for k in missed if not MissReason(int(rec.miss_reason[k])).device)
        who = "the controller's own lateness" if mine * 2 >= len(missed) else "the device's answers"
        return (f": no setpoint in time for {len(missed)} of the {j - lo} SYNCs before it: the "
                f"controller missed steps {missed[0]}-{missed[-1]} ("
                + ", ".join(f"{n} {name}" for name, n in reasons.items()) + f"); {who}")
    if code == codec.EMCY_SYNC_TIMEOUT:
        gaps = np.diff(rec.t_sync[np.isfinite(rec.t_sync)])
        if len(gaps):
            return (f": the longest SYNC interval of the run was {gaps.max() * 1e3:.3g} ms "
                    f"(period {period * 1e3:g} ms)")
    if code == codec.EMCY_HEARTBEAT and rec.pause_s > 0.05:
        return (f": the controller itself did not run for {rec.pause_s * 1e3:.3g} ms at step "
                f"{rec.pause_at} (its heartbeat stopped with it)")
    return ""


class ControllerNode(CanNode):
    """The controller's end (see the module docstring). `bus` is a spec for
    `can_bridge.wire.bus.open_bus` ("virtual", "socketcan:vcan0", "pcan:PCAN_USBBUS1", ...)."""

    def __init__(self, bus: str = "virtual", *, period: float = 1e-3,
                 timing: str | Timing = Timing.LOCKSTEP,
                 sensing: str | Sensing = Sensing.ENCODERS,
                 estimator: str | EstimatorName = EstimatorName.ALPHA_BETA,
                 bandwidth: float = 50.0, position: str = "measured",
                 encoder_offsets: Optional[Sequence[float]] = None,
                 measure_timeout: float = 0.1, sdo_timeout: float = 0.5,
                 max_bad_readings: int = 0, max_missed: int = 20, spin: float = 2e-4,
                 heartbeat_ms: int = 10, heartbeat_timeout_ms: int = 100,
                 torque_tolerance: int = 1, enable_timeout: float = 1.0,
                 rpdo_timeout: int = 10, sync: str | SyncSource = SyncSource.AUTO,
                 sync_trim: float = 0.0, rx: str | RxPath = RxPath.INLINE,
                 rcvbuf: int = 1 << 20, sched: str | Scheduling = Scheduling.DEFAULT,
                 busy_wait: bool = True, answer_reserve: float = 2.5e-4,
                 on_frame: Optional[FrameHook] = None) -> None:
        self.timing = _enum(Timing, timing, "timing")
        self.sensing = _enum(Sensing, sensing, "sensing")
        self.sync = _enum(SyncSource, sync, "sync")
        self.rx = _enum(RxPath, rx, "rx")
        self.sched = _enum(Scheduling, sched, "sched")
        for name, v in (("period", period), ("measure_timeout", measure_timeout),
                        ("sdo_timeout", sdo_timeout), ("enable_timeout", enable_timeout)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise UserError(f"{name} {v!r}: expected a positive finite number of seconds")
        for name, v, lo in (("heartbeat_ms", heartbeat_ms, 1), ("heartbeat_timeout_ms", heartbeat_timeout_ms, 1),
                            ("torque_tolerance", torque_tolerance, 0), ("rpdo_timeout", rpdo_timeout, 1),
                            ("max_missed", max_missed, 1), ("rcvbuf", rcvbuf, 1)):
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise UserError(f"{name} {v!r}: expected an integer >= {lo}")
        for name, v in (("spin", spin), ("sync_trim", sync_trim), ("answer_reserve", answer_reserve)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0 <= v < period):
                raise UserError(f"{name} {v!r}: expected seconds >= 0 and less than the period {period!r}")
        if heartbeat_timeout_ms <= heartbeat_ms or heartbeat_timeout_ms > 0xFFFF:
            raise UserError(f"heartbeat_timeout_ms {heartbeat_timeout_ms!r}: expected more than "
                            f"heartbeat_ms = {heartbeat_ms} and at most 65535")
        try:
            make_estimator(estimator, period, bandwidth, position)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        self.period = float(period)
        self.estimator_name = str(estimator)
        self.bandwidth = float(bandwidth)
        self.position = position
        self.encoder_offsets = list(encoder_offsets) if encoder_offsets is not None else None
        self.measure_timeout = float(measure_timeout)
        self.sdo_timeout = float(sdo_timeout)
        self.max_bad_readings = int(max_bad_readings)
        self.max_missed = int(max_missed)
        self.spin = float(spin)
        self.busy_wait = bool(busy_wait)
        self.answer_reserve = float(answer_reserve)
        self.heartbeat_ms = heartbeat_ms
        self.heartbeat_timeout_ms = heartbeat_timeout_ms
        self.torque_tolerance = torque_tolerance
        self.enable_timeout = float(enable_timeout)
        self.rpdo_timeout = rpdo_timeout     # the drives': how long one may hold a setpoint
        self.sync_trim = float(sync_trim)
        self.rcvbuf = rcvbuf
        self._ksync = None          # can_bridge.master.kernel_sync.KernelSync, opened on first use
        self.loop_heartbeat = 0.0   # s: the loop sends the master heartbeat this often (_quiet)
        self._heartbeat = None      # the master heartbeat's cyclic send task
        self.has_bench = False
        self.can_reset = False      # the bench resets the arm to x0 (else: home it)
        self.connected = False
        self.enabled = False
        self._truth_on = False
        self.emcy: list[tuple[int, int, int, float]] = []   # (node, code, register, time)
        self._booted: set[int] = set()   # nodes that sent a boot-up message since connect()
        hot = codec.ENCODER_IDS + codec.DRIVE_TPDO_IDS + codec.TRUTH_IDS
        svc = (tuple(codec.SDO_TX_BASE + n for n in codec.SDO_NODES) + codec.EMCY_IDS
               + codec.HEARTBEAT_IDS + (codec.MASTER_HEARTBEAT_ID,))   # own heartbeat: to log it
        super().__init__(bus, hot, svc, on_frame, rcvbuf=rcvbuf,
                         own_ids=(codec.MASTER_HEARTBEAT_ID,))
        if self.sync == SyncSource.KERNEL and not self._kernel_capable():
            self.close()
            raise UserError(f"sync = kernel: {self.spec.text} has no kernel broadcast manager "
                            "(SocketCAN with can-bcm only); use sync = auto or loop")

    # ------------------------------------------------------------------ service path
    def _setup_canopen(self) -> None:
        import canopen

        net = self.network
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

    def sdo_read(self, node: int, index: int, sub: int = 0, timeout: Optional[float] = None,
                 fmt: Optional[str] = "<H") -> Any:
        """Upload one object; `fmt` unpacks it (None: the raw bytes). DriveError on an abort
        or no answer."""
        sdo = self.nodes[node].sdo
        if timeout is not None:
            sdo.RESPONSE_TIMEOUT = timeout
        try:
            with _sdo_errors(node, "read", index, sub, sdo.RESPONSE_TIMEOUT):
                data = sdo.upload(index, sub)
        finally:
            sdo.RESPONSE_TIMEOUT = self.sdo_timeout
        if fmt is None:
            return bytes(data)
        return struct.unpack(fmt, bytes(data)[:struct.calcsize(fmt)])[0]

    def sdo_write(self, node: int, index: int, data: bytes, sub: int = 0) -> None:
        """Download one object; DriveError on an abort or no answer."""
        with _sdo_errors(node, "write", index, sub, self.sdo_timeout):
            self.nodes[node].sdo.download(index, sub, data)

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
                        self.sdo_read(n, od.DEVICE_TYPE, fmt="<I", timeout=0.2)
                        break
                    except DriveError:
                        if time.monotonic() > deadline:
                            raise DriveError(
                                f"drive {n} (node {n}) did not answer within {timeout:g} s on "
                                f"{self.spec.text}: is the plant (hil plant) running?") from None
            if bench is not False:
                try:
                    self.sdo_read(codec.BENCH_NODE, od.DEVICE_TYPE, fmt="<I", timeout=0.3)
                    self.has_bench = True
                except DriveError:
                    if bench:
                        raise DriveError(f"bench node 0x{codec.BENCH_NODE:02X} did not answer: "
                                         "no simulator on this bus?") from None
                    self.has_bench = False
        finally:
            sdo_log.setLevel(level)
        for n in codec.DRIVE_NODES + ((codec.BENCH_NODE,) if self.has_bench else ()):
            self._refuse_twins(n)
        # identity and PDO mapping (0x1018, 0x1400-0x1A00): a mis-configured drive stops here
        self.identity = conformance.check_drives(self.sdo_read, codec.DRIVE_NODES)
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
        for n in codec.DRIVE_NODES:
            rated = self.sdo_read(n, od.MOTOR_RATED_TORQUE, fmt="<I")
            if rated != codec.RATED_TORQUE_MNM:
                raise DriveError(f"drive {n}: motor rated torque 0x6076 = {rated} mN.m, the bus "
                                 f"is scaled for {codec.RATED_TORQUE_MNM} mN.m (codec.RATED_TORQUE_MNM)")
            self.sdo_write(n, od.MAX_TORQUE, struct.pack("<H", codec.TORQUE_LIMIT_PERMILLE))
            self.sdo_write(n, od.MODES_OF_OPERATION, struct.pack("<b", MODE_CST))
            cia402_master.check_mode(self.sdo_read, n, " (cyclic synchronous torque)")
        if self.has_bench:
            self.can_reset = bool(self.sdo_read(codec.BENCH_NODE, od.BENCH_RESET_AVAILABLE, fmt="<B"))
            period = self.sdo_read(codec.BENCH_NODE, od.BENCH_PERIOD, fmt="<d")
            if abs(period - self.period) > 1e-12 * max(1.0, self.period):
                raise DriveError(f"the plant steps {period:g} s per SYNC, the controller runs at "
                                 f"{self.period:g} s: start both with the same period")
            if self.sensing == Sensing.IDEAL:
                self.configure_bench(truth_stream=True)
                self._truth_on = True      # turned off again by close()
        elif self.sensing == Sensing.IDEAL:
            raise DriveError("sensing='ideal' needs the bench node (simulator only)")
        self._start_heartbeat()
        self.connected = True

    def _refuse_twins(self, node: int) -> None:
        """Two devices answering one node id would both act on our commands: refuse."""
        answers = []
        cob = codec.SDO_TX_BASE + node

        def count(can_id, data, ts):
            answers.append(bytes(data))

        self.network.subscribe(cob, count)
        try:
            self.sdo_read(node, od.DEVICE_TYPE, fmt="<I")
            time.sleep(0.02)   # a twin answers the same request within microseconds
        finally:
            self.network.unsubscribe(cob, count)
        if len(answers) > 1:
            raise DriveError(f"node 0x{node:02X}: {len(answers)} devices answer its SDO requests "
                             f"on {self.spec.text}: node id {node} is used twice (another plant "
                             "or master on the bus?)")

    def _start_heartbeat(self) -> None:
        """The master's heartbeat (0x77F), which the drives consume (0x1016): kernel-timed on
        SocketCAN (broadcast manager), a python-can thread on other interfaces."""
        if self._heartbeat is not None:
            return
        import can
        msg = can.Message(arbitration_id=codec.MASTER_HEARTBEAT_ID, is_extended_id=False,
                          data=codec.encode_heartbeat(codec.NMT_OPERATIONAL))
        self._heartbeat = self._svc_bus.send_periodic(msg, self.heartbeat_ms * 1e-3)

    def _configure_watchdogs(self, timing: Timing) -> None:
        """Before every trial: the communication cycle (SYNC monitoring; 0 in lockstep, where
        SYNC is not periodic) and the master heartbeat the drives consume, read back; and the
        objects the torques depend on, verified."""
        cycle = int(round(self.period * 1e6)) if timing == Timing.REALTIME else 0
        consumer = codec.MASTER_NODE << 16 | self.heartbeat_timeout_ms
        for n in codec.DRIVE_NODES:
            self.sdo_write(n, od.COMMUNICATION_CYCLE, struct.pack("<I", cycle))
            self.sdo_write(n, od.CONSUMER_HEARTBEAT, struct.pack("<I", consumer), sub=1)
            for index, sub, want, what in ((od.COMMUNICATION_CYCLE, 0, cycle, "communication cycle 0x1006"),
                                           (od.CONSUMER_HEARTBEAT, 1, consumer, "consumer heartbeat 0x1016:1"),
                                           (od.MAX_TORQUE, 0, codec.TORQUE_LIMIT_PERMILLE, "max torque 0x6072"),
                                           (od.MOTOR_RATED_TORQUE, 0, codec.RATED_TORQUE_MNM,
                                            "motor rated torque 0x6076")):
                fmt = "<H" if index == od.MAX_TORQUE else "<I"
                got = self.sdo_read(n, index, sub, fmt=fmt)
                if got != want:
                    raise DriveError(f"drive {n}: {what} reads {got}, expected {want}: the drive "
                                     "does not keep what the controller configured")

    def configure_bench(self, *, truth_stream: Optional[bool] = None,
                        setpoint_timing: Optional[str] = None) -> None:
        """Bench-only settings of the stand-in plant (SDO to node 0x20)."""
        self._need_bench("configure_bench")
        if truth_stream is not None:
            self.sdo_write(codec.BENCH_NODE, od.BENCH_TRUTH_STREAM, bytes((int(bool(truth_stream)),)))
        if setpoint_timing is not None:
            st = _enum(SetpointTiming, setpoint_timing, "setpoint timing")
            self.sdo_write(codec.BENCH_NODE, od.BENCH_SETPOINT_TIMING,
                           bytes((list(SetpointTiming).index(st),)))

    def reset_plant(self, x0: Optional[Sequence[float]] = None) -> None:
        """Bench only: put the FMU back to x0 (default: the plant's x0). The SDO response
        to 0x2000 comes after the reset. On the real robot this is a homing move."""
        self._need_bench("reset_plant")
        if not self.can_reset:
            raise UserError(f"reset_plant: the bench on {self.spec.text} does not reset the arm "
                            "(a plant started with --no-reset): home it instead")
        if x0 is not None:
            x = np.asarray(x0, dtype=float).reshape(6)
            if not np.all(np.isfinite(x)):
                raise UserError(f"x0 must be finite, got {x.tolist()}")
            self.sdo_write(codec.BENCH_NODE, od.BENCH_X0, struct.pack("<6d", *x))
        self.sdo_write(codec.BENCH_NODE, od.BENCH_COMMAND, bytes((od.BENCH_RESET,)))

    def mark_trial(self) -> None:
        """Bench only: a trial starts where the arm is (homed, not reset): the stand-in's
        fault windows count it as they count a reset."""
        self._need_bench("mark_trial")
        self.sdo_write(codec.BENCH_NODE, od.BENCH_COMMAND, bytes((od.BENCH_MARK,)))

    def _need_bench(self, what: str) -> None:
        if not self.connected and not self.has_bench:
            raise UserError(f"{what}: connect() first")
        if not self.has_bench:
            raise UserError(f"{what}: no bench node on {self.spec.text} (a real robot): "
                            "home the arm instead")

    # ------------------------------------------------------------------ drive enable/disable
    def drive_states(self) -> list[State]:
        return [state_from_statusword(self.sdo_read(n, od.STATUSWORD)) for n in codec.DRIVE_NODES]

    def enable(self, timeout: Optional[float] = None, timing: Optional[Timing] = None) -> None:
        """CiA 402 start-up of every drive (cia402_master.enable), after checking that no
        node rebooted since connect() and that every drive is still in mode 10."""
        if not self.connected:
            raise UserError("enable: connect() first")
        rebooted = sorted(self._booted & set(codec.DRIVE_NODES + codec.ENCODER_NODES))
        if rebooted:   # a boot-up message since connect(): the node is pre-operational again
            raise DriveError(f"node 0x{rebooted[0]:02X} rebooted (boot-up message) since "
                             "connect(): connect() again")
        for n in codec.DRIVE_NODES:
            cia402_master.check_mode(self.sdo_read, n, ": connect() again")
        self._configure_watchdogs(timing or self.timing)
        cia402_master.enable(self.sdo_read, self.sdo_write, codec.DRIVE_NODES,
                             self.enable_timeout if timeout is None else timeout)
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
                    self.sdo_write(n, od.CONTROLWORD, cia402_master.controlword(cw))
                except Exception as exc:
                    problems.append(str(exc))
        return problems

    # ------------------------------------------------------------------ the run
    def run(self, policy: Policy, n_steps: int, *, x0_hint: Optional[Sequence[float]] = None,
            timing: Optional[str] = None, enable: bool = True, until=None,
            start_check=None) -> RunRecord:
        """One trial of n_steps setpoints (n_steps + 1 SYNCs); see the module docstring.
        `until(j, x) -> bool` ends the run early (homing); `start_check(x0) -> str` refuses
        the measured start with that message (see sync_loop.run_loop)."""
        timing = _enum(Timing, timing or self.timing, "timing")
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
               "rx_stale": 0, "rx_duplicate": 0, "rx_bad_id": 0, "rx_bad_length": 0,
               "rx_error_frames": 0, "rx_heartbeat": 0, "tx_heartbeat": 0, "tx_hold": 0,
               "invalid_readings": 0, "lost_readings": 0}

        self.port.drain()
        emcy0 = len(self.emcy)
        sync = self._kernel_sync() if timing == Timing.REALTIME else None
        self._quiet(True, timing, sync is not None)
        restore = thread_scheduling(self.sched)   # the loop's thread, for this run
        cpus = host.cpus()
        if timing == Timing.REALTIME:   # a CPU of its own where there are two, memory locked
            host.place("loop")
            host.lock_memory()
        gc_was_on = gc.isenabled()
        gc.disable()   # a collection pauses for ms: not inside the 1 kHz loop
        self._base = (self.port.tx, self.port.rx)   # the record's totals count this run only
        try:
            if enable:
                self.enable(timing=timing)
            if sync is not None:
                first = [(fid, codec.encode_rpdo(CW_ENABLE_OPERATION, 0)) for fid in codec.DRIVE_RPDO_IDS]
                sync.start(n_steps, rec, cnt, self.port, first=first, busy=self.busy_wait)
            run_loop(self, policy, n_steps, timing, rec, est, unwrap, cnt, sync=sync,
                     until=until, start_check=start_check)
        except Abort as exc:
            rec.errors.extend(self.disable(safe=True))   # first the drives, then the story
            why = str(exc) + (self.last_emcy(exc.node) if exc.node is not None else "")
            if exc.node is not None:
                why += _whose(rec, self._emcy_code(exc.node), self.rpdo_timeout, self.period)
            rec.aborted, rec.abort_reason = True, why
            rec.errors.insert(0, why)
        except BaseException as exc:    # Ctrl-C, bus errors, bugs: safe state, then raise
            rec.aborted, rec.abort_reason, rec.exception = True, f"{type(exc).__name__}: {exc}", exc
            rec.errors.extend(self.disable(safe=True))
            if sync is not None:
                rec.errors.extend(sync.stop())
            self._finish(rec, cnt, emcy0, sync)
            raise
        else:
            rec.errors.extend(self.disable(safe=False))
        finally:
            if sync is not None:    # the drives are safe: now the kernel's SYNC stops
                rec.errors.extend(sync.stop())
                off = kernel_sync.epoch_offset()   # the loop ran on the kernel's clock
                for a in (rec.t_sync, rec.t_meas, rec.t_sent, rec.t_answer):
                    a -= off
                rec.t0, rec.sync = rec.t_sync[0], "kernel"
            if sync is None:    # the answers after the last step (the log, ground truth)
                try:
                    self._drain_counted(cnt)
                except Exception:
                    pass
            self._quiet(False, timing)
            restore()
            host.unplace(cpus)
            if gc_was_on:
                gc.enable()
        self._finish(rec, cnt, emcy0, sync)
        return rec

    def _quiet(self, on: bool, timing: Timing, kernel: bool = False) -> None:
        """A run's service path: no thread of this process wakes for periodic frames. The
        heartbeats (the nodes', and ours when the kernel sends it) come through the hot path,
        where the loop logs them and spots a boot-up; the service path keeps SDO answers and
        EMCY. A master heartbeat sent by a thread (interfaces without a broadcast manager) is
        sent by the loop itself in real time (`loop_heartbeat`): a thread that must take the
        interpreter lock on time costs the loop its own timing."""
        import can
        task = self._heartbeat
        threaded = isinstance(task, can.broadcastmanager.ThreadBasedCyclicSendTask)
        sdo = tuple(codec.SDO_TX_BASE + n for n in codec.SDO_NODES)
        # ours only where the kernel sends it: a send from this process is logged as it leaves
        periodic = codec.HEARTBEAT_IDS + (() if threaded else (codec.MASTER_HEARTBEAT_ID,))
        if on:
            self.refilter(self.hot_ids + periodic + (kernel_sync.STREAM_IDS if kernel else ()),
                          sdo + codec.EMCY_IDS)
        else:
            self.refilter(self.hot_ids, self.svc_ids)
        self.loop_heartbeat = 0.0
        if timing == Timing.REALTIME and threaded:
            if on:
                task.stop()
                self.loop_heartbeat = self.heartbeat_ms * 1e-3
            else:
                task.start()

    def _kernel_capable(self) -> bool:
        return isinstance(self.port, SocketcanPort) and kernel_sync.bcm_available()

    def _kernel_sync(self):
        """The kernel's SYNC for a real-time run, or None: the loop sends SYNC itself."""
        if self.sync == SyncSource.LOOP or not self._kernel_capable():
            return None
        if self._ksync is None:
            self._ksync = kernel_sync.KernelSync(self.spec, self.period, self.sync_trim, self.rcvbuf,
                                     self.measure_timeout, poll=self.spin > 0)
        return self._ksync

    def _drain_counted(self, cnt: dict) -> None:
        """Read what is queued after the run; its heartbeats are counted as heartbeats, so the
        record's totals less its heartbeats are hot-path frames (harness.verdicts)."""
        quiet = self._quiet_ids
        while (r := self.port.recv(0.0)) is not None:
            if r[0] in quiet:
                cnt["rx_heartbeat"] += 1

    _quiet_ids = frozenset((codec.MASTER_HEARTBEAT_ID,) + codec.HEARTBEAT_IDS)

    def _finish(self, rec: RunRecord, cnt: dict, emcy0: int, sync=None) -> None:
        kernel = sync.sent if sync is not None else 0   # SYNCs the kernel sent for us
        rec.frames_tx = {"sync": cnt["tx_sync"], "rpdo": cnt["tx_rpdo"],
                         "heartbeat": cnt["tx_heartbeat"], "held": cnt["tx_hold"],
                         "total": self.port.tx - self._base[0] + kernel}
        rec.frames_rx = {k[3:] if k.startswith("rx_") else k: v for k, v in cnt.items()
                         if not k.startswith("tx_")}
        rec.frames_rx["total"] = self.port.rx - self._base[1]
        rec.emcy = list(self.emcy[emcy0:])
        for node, code, reg, _t in rec.emcy:
            rec.errors.append(f"EMCY node 0x{node:02X}: code 0x{code:04X}, register 0x{reg:02X}")

    def last_emcy(self, node: int) -> str:
        """", EMCY 0xCODE" of the node's latest emergency message, or ""."""
        code = self._emcy_code(node)
        return "" if code is None else f", EMCY 0x{code:04X}"

    def _emcy_code(self, node: int) -> Optional[int]:
        if not any(n == node for n, *_ in self.emcy):
            time.sleep(0.01)   # the EMCY may still be on its way through the service path
        for n, code, reg, _t in reversed(self.emcy):
            if n == node:
                return code
        return None

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        if self.enabled:
            self.disable(safe=True)
        if self._truth_on:
            try:
                self.sdo_write(codec.BENCH_NODE, od.BENCH_TRUTH_STREAM, b"\x00")
            except Exception:
                pass
        if self._heartbeat is not None:
            self._heartbeat.stop()
        if self._ksync is not None:
            self._ksync.close()
        self._close_buses()


@contextlib.contextmanager
def _sdo_errors(node: int, what: str, index: int, sub: int, timeout: float):
    """canopen's SDO errors as one-line DriveErrors naming the node and the object."""
    try:
        yield
    except SdoAbortedError as exc:
        raise DriveError(f"node 0x{node:02X}: SDO {what} 0x{index:04X}:{sub} refused "
                         f"(abort code 0x{exc.code:08X})") from None
    except SdoCommunicationError as exc:
        raise DriveError(f"node 0x{node:02X} did not answer SDO {what} 0x{index:04X}:{sub} "
                         f"within {timeout:.2g} s ({exc})") from None
