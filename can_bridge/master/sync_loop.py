"""The controller's SYNC loop: one run of n steps on the hot path (see controller_node).

For j = 0..n: SYNC j goes out (lockstep: in one burst after step j-1's setpoints; real time:
on the clock, from the loop or, on SocketCAN, from the kernel, see kernel_sync), the loop
collects the answer, judges it, estimates x_j, calls the policy, clamps, encodes and sends
(or queues for the next burst). A fault raises `Abort`; the caller makes the drives safe.

The answer. A step needs, from each drive, a TPDO1 that reached the bus after SYNC j left,
and from each encoder, a reading carrying SYNC j's counter (with ideal sensing: the bench
truth frames instead of the encoders). Order does not matter: on a real bus the devices
answering one SYNC lose arbitration to lower identifiers, so the drives' TPDOs (0x181-0x183)
come before the encoders' frames (0x191-0x193). "After SYNC j left" is judged by the time a
frame reached the bus (`Port.stamps`: kernel receive stamps on SocketCAN, the sender's on
the virtual bus) against SYNC j's own: its kernel timestamp (kernel SYNC) or the loop's stamp
just before it sent it; on interfaces with their own clocks, whatever is queued before SYNC
leaves is read first and is stale. A frame a step does not need (stale, a duplicate, a
stranger) is counted, never used, and never extends the wait.

Deadlines. Lockstep: the answer must be complete within `measure_timeout` of SYNC leaving (a
guard against a dead plant, not a schedule). Real time: step j's setpoints must be sent before
SYNC j+1 (its deadline); the loop waits for missing frames until `answer_reserve` before it,
then goes on without them. Before anything is declared missing or late, everything already
received is read. A miss says whose it was (`MissReason`): the device's (frames missing, or
its answer reached the bus after the deadline) or the controller's (its SYNC left late, it
read a timely answer late, its policy or its send was late); an abort says the same in words,
with how late, and a pause of the loop's own clock (the host did not run it) when there was
one. Busy waiting (`busy_wait`, real time): the loop polls instead of sleeping, because a CPU
that idles wakes late (measured: 3-4 ms every 512 ms on this project's CI VMs, 0.1-1 ms in
the UML guest). It holds the interpreter lock while it polls (short releases would starve a
waiting thread, see YIELD_EVERY; a sleep hands the lock to every thread waiting at once,
measured: 2-3 ms stalls); a thread that waits for it takes it after the switch interval, or
when the policy releases it (daqp does). During a run no thread of this process needs it
periodically (ControllerNode._quiet).

Besides the answer itself, every step checks that each drive applied a torque the controller
commanded: its torque actual must equal (within `torque_tolerance` per mille) the setpoint
latched at this SYNC or at the one before (CST drives apply a setpoint one cycle later), or,
rarely, one of the last RECENT: lost RPDOs make a drive hold an older one until its RPDO
watchdog fires. No internal-limit bit may show in the statusword; anything else is a rogue
torque. Per-frame work is kept to dictionary look-ups and struct unpacking, and the clock is
read only where a decision needs it (in the UML guest a clock read is a ~25 us syscall).
"""
from __future__ import annotations

import math
import time
import traceback

import numpy as np

from collections import deque

from can_bridge.wire import codec
from can_bridge.wire.bus import ERROR_FRAME
from can_bridge.device.cia402 import (CW_ENABLE_OPERATION, SW_INTERNAL_LIMIT, is_fault,
                               is_operation_enabled)
from can_bridge.wire.record import MissReason, RunRecord
from can_bridge.wire.settings import Sensing, Timing
from plants.params import TORQUE_LIMIT


SW_OPERATION_ENABLED = 0x27   # the 0x6F-masked statusword of Operation enabled
assert is_operation_enabled(SW_OPERATION_ENABLED) and not is_operation_enabled(0x23)
RECENT = 10   # cycles a drive may hold a setpoint without RPDO (its RPDO watchdog's default)
# Lockstep with an in-sender plant never blocks, and a thread waiting for the interpreter
# lock is starved by short releases (a C call that drops it for microseconds resets the
# waiter's switch timer): a 10 ms heartbeat thread went 100 ms without running. So the
# loop sleeps YIELD_S every YIELD_EVERY of wall time, and the service threads run then.
YIELD_EVERY = 5e-3
YIELD_S = 50e-6
PAUSE = 2e-3         # s: a gap of the loop's own clock beyond what it waited is a pause
HOLD_EVERY = 4       # missed steps between two sends of the held setpoints (real time)
CHECK_EVERY = 16     # frames between clock reads while frames keep coming


class Abort(Exception):
    """A fault that ends the run: the message says which step and why; `node` names a
    drive whose EMCY explains it (looked up after the drives are safe)."""

    def __init__(self, message: str, node: int | None = None):
        super().__init__(message)
        self.node = node


class Answer:
    """What arrived for one SYNC."""

    __slots__ = ("encoders", "drives", "truth_mask", "counts", "valid", "truth",
                 "torque", "t_last", "late")

    def __init__(self) -> None:
        self.encoders = self.drives = self.truth_mask = 0   # bit masks of joints heard
        self.torque = [0, 0, 0]  # torque actual, per mille
        self.counts = [-1, -1, -1]
        self.valid = [False, False, False]
        self.truth = [math.nan] * 6
        self.t_last = -math.inf   # when the last frame it used reached the bus (frame clock)
        self.late: list = []      # (name, frame time) of frames used after the answer deadline

    def missing(self, ideal: bool = False) -> list[str]:
        out = [f"drive {k + 1}" for k in range(3) if not self.drives >> k & 1]
        if ideal:
            return out + [f"bench truth {k + 1}" for k in range(3) if not self.truth_mask >> k & 1]
        return out + [f"encoder {k + 1}" for k in range(3) if not self.encoders >> k & 1]


def _ms(s: float) -> str:
    return f"{s * 1e3:.3g} ms"


def run_loop(node, policy, n: int, timing: Timing, rec: RunRecord, est, unwrap, cnt: dict,
             sync=None, until=None, start_check=None) -> None:
    """The loop (see the module docstring); `node` is the ControllerNode (settings, port).
    `sync`: real time with SYNC from the kernel (can_bridge.master.kernel_sync.KernelSync, started):
    each step waits for its SYNC on the wire, setpoints go through it. `until(j, x)`: True
    ends the run after measuring x_j (homing); `start_check(x0)`: a message refuses the
    measured start (the run aborts before any torque is commanded)."""
    port = node.port
    send, send_many = port.send, port.send_many
    recv = port.recv_frame
    over = None           # kernel SYNC: the next SYNC's time once it is on the wire
    if sync is not None:
        recv, send_many, over = sync.recv, sync.send_many, sync.over
    stamped = port.stamps            # frame times comparable with the loop's SYNC stamps
    # the loop's clock: perf_counter (monotonic); with the kernel's SYNC every decision is
    # about the wire's timestamps, so the loop runs on their clock (CLOCK_REALTIME): the
    # two disagree by up to 0.7 ms at times in the UML guest (measured), the caller maps
    # the record back (ControllerNode.run)
    now = time.time if sync is not None else time.perf_counter
    wall = time.time
    T = node.period
    realtime = timing == Timing.REALTIME
    busy = realtime and node.busy_wait
    ideal = node.sensing == Sensing.IDEAL
    ndarray = np.ndarray
    encoder_of = {fid: i for i, fid in enumerate(codec.ENCODER_IDS)}
    drive_of = {fid: i for i, fid in enumerate(codec.DRIVE_TPDO_IDS)}
    truth_of = {fid: i for i, fid in enumerate(codec.TRUTH_IDS)}
    quiet_ids = frozenset((codec.MASTER_HEARTBEAT_ID,) + codec.HEARTBEAT_IDS)   # logged only
    node_of_heartbeat = {codec.HEARTBEAT_BASE + nd: nd for nd in codec.ALL_NODES}
    hb_every = getattr(node, "loop_heartbeat", 0.0)
    hb_frame = codec.encode_heartbeat(codec.NMT_OPERATIONAL)
    booted = getattr(node, "_booted", set())
    rpdo_ids = codec.DRIVE_RPDO_IDS
    encoder_fields, decode_tpdo, decode_truth = (codec.encoder_fields, codec.decode_tpdo,
                                                 codec.decode_truth)
    need = 0x3F     # heard: the drives (bits 0-2), the encoders or the bench truth (bits 3-5)

    def note(text: str) -> None:
        if len(rec.errors) < 50:
            rec.errors.append(text)

    def bad_length(j, fid, data):   # off the hot path: only for malformed frames
        cnt["rx_bad_length"] += 1
        note(f"SYNC {j}: CAN frame 0x{fid:03X} with {len(data)} data bytes ignored")

    def lateness(j, a: Answer, t_sync: float, w_sync: float, t_left: float, pause: float) -> str:
        """Whose lateness an incomplete or late answer was, in words (off the hot path)."""
        parts = []
        if t_left - t_sync > PAUSE:
            parts.append(f"SYNC {j} left {_ms(t_left - t_sync)} after the loop stamped it "
                         "(the controller's process was not running)")
        for name, t in a.late:
            parts.append(f"{name} reached the bus {_ms(t - w_sync)} after SYNC")
        if pause > PAUSE:
            parts.append(f"the loop itself did not run for {_ms(pause)} (a pause of this host, "
                         "seen by its own clock)")
        return "; ".join(parts)

    unit, lim = codec.TORQUE_UNIT, TORQUE_LIMIT
    max_bad = node.max_bad_readings
    reserve = min(node.answer_reserve, 0.5 * T) if realtime else 0.0
    bad_run = [0, 0, 0]     # consecutive unusable readings per encoder
    missed_run = 0          # consecutive periods without a usable answer (real time)
    late_frames: list[tuple[int, bytes]] = []   # real time: setpoints that missed their slot
    late_permille = [0, 0, 0]
    # the first SYNC's setpoints: a drive buffers synchronous RPDO data until the next SYNC,
    # so a stale buffer (the previous run's disable) is overwritten before SYNC 0
    first = [(rpdo_ids[k], codec.encode_rpdo(CW_ENABLE_OPERATION, 0)) for k in range(3)]
    outbox: list[tuple[int, bytes]] = [] if realtime else first   # lockstep: the next burst
    # real time, a run of missed steps: the last setpoints again, at its first step and
    # every HOLD_EVERY, so the drives' RPDO watchdog (10 SYNCs) stays the guard against a
    # dead controller (CANopen masters send process data every cycle), and a controller
    # that is behind catches up without a send a step; its own misses are bounded by
    # max_missed, and counted
    held = first
    est_x, q_meas, enc_raw, enc_status, enc_valid = (rec.x, rec.q_meas, rec.enc_raw,
                                                     rec.enc_status, rec.enc_valid)
    statusword, torque_actual, truth_x = rec.statusword, rec.torque_actual, rec.truth_x
    spin = node.spin
    poll = port.poll_timeout
    step_timeout = node.measure_timeout
    tol = node.torque_tolerance
    latched = [0, 0, 0]         # per mille the drives hold: the last setpoints sent
    latched_now = latched_before = (0, 0, 0)   # ... when SYNC j and SYNC j-1 left
    recent = deque([(0, 0, 0)], maxlen=getattr(node, "rpdo_timeout", RECENT))  # ... since the RPDO watchdog
    if realtime:        # with the kernel's SYNC: before its task starts (KernelSync.start)
        if sync is None:
            send_many(first)
        cnt["tx_rpdo"] += 3
    if sync is not None:
        sync.go()        # the kernel's SYNC 0 leaves now, the loop ready to read it
    t0 = now() + (2 * T if realtime else 0.0)
    rec.t0 = t0
    next_yield = t0 + YIELD_EVERY
    next_hb = 0.0
    longest = 0.0
    for j in range(n + 1):
        c = j % codec.SYNC_COUNTER_MAX + 1
        # ---- SYNC j: when it left, on the loop's clock (t_sync) and on the frames' (w_sync)
        if sync is not None:    # the kernel sent it: its time on the wire
            t_sync, w_sync = sync.wait(j)
            t_left = t_sync
        else:
            if realtime:
                target = t0 + j * T
                t_sync = now()
                r = target - t_sync - spin
                if r > 0 and not busy:
                    time.sleep(r)
                    t_sync = now()
                while t_sync < target:
                    t_sync = now()
            else:
                t_sync = now()
                if t_sync >= next_yield:
                    time.sleep(YIELD_S)
                    t_sync = now()
                    next_yield = t_sync + YIELD_EVERY
            if stamped:
                w_sync = wall()
            else:             # what is queued now came before this SYNC: stale
                w_sync = -math.inf
                while True:
                    r = recv(0.0)
                    if r is None:
                        break
                    if r[0] in quiet_ids:
                        cnt["rx_heartbeat"] += 1
                    elif r[0] != ERROR_FRAME:
                        cnt["rx_stale"] += 1
            if outbox:   # lockstep: this step's setpoints, then the SYNC, in one burst
                outbox.append((codec.SYNC_ID, bytes((c,))))
                send_many(outbox)
                cnt["tx_rpdo"] += len(outbox) - 1
                outbox = []
            else:
                send(codec.SYNC_ID, bytes((c,)))
            t_left = now()
            if hb_every and t_left >= next_hb:   # the master heartbeat (see ControllerNode._quiet)
                send(codec.MASTER_HEARTBEAT_ID, hb_frame)
                cnt["tx_heartbeat"] += 1
                next_hb = t_left + hb_every
        latched_before, latched_now = latched_now, tuple(latched if sync is None else sync.latched)
        recent.append(latched_now)
        cnt["tx_sync"] += 1
        rec.t_sync[j] = t_sync
        if late_frames:    # late setpoints of the previous step: after this SYNC
            send_many(late_frames)
            cnt["tx_rpdo"] += len(late_frames)
            rec.t_sent[j - 1] = now()
            late_frames = []
            latched = list(late_permille)
        # ---- collect the answer to SYNC j (see the module docstring)
        if sync is not None:
            deadline = sync.deadline
        elif realtime:
            deadline = t0 + (j + 1) * T
        else:
            deadline = t_left + step_timeout
        wait_until = deadline - reserve
        w_deadline = w_sync + (deadline - t_sync)     # the deadline on the frames' clock
        span = T if realtime else step_timeout
        a = Answer()
        heard = 0
        pause = 0.0
        t_prev = t_left
        tmo = 0.0
        draining = False
        k = 0
        while True:
            if draining:
                r = recv(0.0)
                if r is None:
                    break
            else:
                r = recv(tmo)
                k += 1
                if r is None and over is not None and over() is not None:
                    draining = True   # the next SYNC is on the wire: the period is over, no
                    continue          # clock to read (a step that is behind catches up)
                if r is None or k >= CHECK_EVERY:
                    k = 0
                    t = now()
                    gap = t - t_prev - tmo
                    if gap > pause:
                        pause = gap
                    t_prev = t
                    left = wait_until - t
                    if left <= 0:
                        draining = True      # everything already received, then judge
                        tmo = 0.0
                    elif busy:
                        tmo = poll
                    else:
                        tmo = span   # power-of-two fractions: the socket timeout rarely changes
                        while tmo > left and tmo > span / 64:
                            tmo *= 0.5
                    if r is None:
                        continue
            fid, data, ts = r
            i = encoder_of.get(fid)
            if i is not None:
                if len(data) != 4:
                    bad_length(j, fid, data)
                    continue
                angle, status, ok, counter = encoder_fields(data)
                if counter != c or ts < w_sync:
                    cnt["rx_stale"] += 1
                    continue
                cnt["rx_encoder"] += 1
                if a.encoders >> i & 1:
                    cnt["rx_duplicate"] += 1
                    continue
                a.encoders |= 1 << i
                a.counts[i] = angle
                a.valid[i] = ok
                enc_raw[j, i] = angle
                enc_status[j, i] = status
                enc_valid[j, i] = ok
                if not ideal:
                    heard |= 8 << i
                    if ts > a.t_last:
                        a.t_last = ts
                    if ts > w_deadline:
                        a.late.append((f"encoder {i + 1}", ts))
                    if heard == need:
                        break
                continue
            i = drive_of.get(fid)
            if i is not None:
                if len(data) != 4:
                    bad_length(j, fid, data)
                    continue
                if ts < w_sync:   # sent before this SYNC: an older SYNC's
                    cnt["rx_stale"] += 1
                    continue
                cnt["rx_tpdo"] += 1
                if a.drives >> i & 1:
                    cnt["rx_duplicate"] += 1
                    continue
                sw, ta = decode_tpdo(data)
                statusword[j, i] = sw
                torque_actual[j, i] = ta * unit
                a.torque[i] = ta
                a.drives |= 1 << i
                heard |= 1 << i
                if ts > a.t_last:
                    a.t_last = ts
                if ts > w_deadline:
                    a.late.append((f"drive {i + 1}", ts))
                if heard == need:
                    break
                continue
            i = truth_of.get(fid)
            if i is not None:
                if len(data) != 8:
                    bad_length(j, fid, data)
                    continue
                cnt["rx_truth"] += 1
                if not ideal:
                    continue        # ground truth for the log: not this step's business
                if ts < w_sync:
                    cnt["rx_stale"] += 1
                    continue
                a.truth[i], a.truth[3 + i] = decode_truth(data)
                a.truth_mask |= 1 << i
                heard |= 8 << i
                if ts > a.t_last:
                    a.t_last = ts
                if heard == need:
                    break
                continue
            if fid == ERROR_FRAME:
                cnt["rx_error_frames"] += 1
            elif fid in quiet_ids:
                cnt["rx_heartbeat"] += 1
                if data[:1] == b"\x00" and fid in node_of_heartbeat:   # a boot-up message
                    booted.add(node_of_heartbeat[fid])
            else:
                cnt["rx_bad_id"] += 1
                note(f"SYNC {j}: unexpected CAN frame 0x{fid:03X} ignored")
        t_next = over() if over is not None else None
        t_meas = now() if t_next is None else t_next   # behind: at least the next SYNC's time
        gap = t_meas - t_prev - tmo
        if gap > pause:
            pause = gap
        if pause > longest:
            longest = rec.pause_s = pause
            rec.pause_at = j
        if stamped and a.t_last > -math.inf:
            rec.t_answer[j] = t_sync + (a.t_last - w_sync)
        # ---- judge the answer: in real time anything missing at the deadline is a miss (a
        # frame may still come: late, not lost); in lockstep a missing drive or bench truth
        # frame ends the run, a missing encoder reading is a lost one (max_bad_readings)
        if (realtime and heard != need) or a.drives != 7 or (ideal and a.truth_mask != 7):
            missing = ", ".join(a.missing(ideal))
            why = lateness(j, a, t_sync, w_sync, t_left, pause)
            if not realtime:
                raise Abort(f"SYNC {j}: no complete answer within {step_timeout:g} s of SYNC "
                            f"(missing: {missing})" + (f"; {why}" if why else ""))
            missed_run += 1
            if j < n:
                rec.miss[j], rec.miss_reason[j] = True, (
                    MissReason.SYNC_LATE if t_left >= deadline else
                    MissReason.NO_TRUTH if a.drives == 7 and ideal else MissReason.NO_ANSWER)
            for kk in range(3):      # the estimator still lives through this period
                est.update(kk, None)
            if missed_run > node.max_missed:
                raise Abort(f"SYNC {j}: {missed_run} consecutive periods without a complete "
                            f"answer in time (missing now: {missing})" + (f"; {why}" if why else ""))
            if j < n and missed_run % HOLD_EVERY == 1:   # the drives keep their setpoints, fed
                send_many(held)
                cnt["tx_rpdo"] += 3
                cnt["tx_hold"] += 1
            continue
        rec.t_meas[j] = t_meas
        for kk in range(3):
            st = int(statusword[j, kk])
            if st & 0x6F != SW_OPERATION_ENABLED:     # is_operation_enabled, inlined
                if is_fault(st):
                    raise Abort(f"SYNC {j}: drive {kk + 1} in Fault (statusword 0x{st:04X})",
                                node=codec.DRIVE_NODES[kk])
                raise Abort(f"SYNC {j}: drive {kk + 1} not in Operation enabled "
                            f"(statusword 0x{st:04X})")
            ta = a.torque[kk]
            if (abs(ta - latched_now[kk]) > tol and abs(ta - latched_before[kk]) > tol
                    and all(abs(ta - old[kk]) > tol for old in recent)):
                raise Abort(f"SYNC {j}: drive {kk + 1} applies {ta} per mille, commanded "
                            f"{latched_now[kk]} (rogue torque: a setpoint the controller did not send?)")
            if st & SW_INTERNAL_LIMIT:
                raise Abort(f"SYNC {j}: drive {kk + 1} limits the torque (statusword 0x{st:04X}: "
                            "internal limit active; max torque 0x6072 changed?)")
        valid = a.valid
        for kk in range(3):
            if not a.encoders >> kk & 1:
                cnt["lost_readings"] += 1
                valid[kk] = False
            elif not valid[kk]:
                cnt["invalid_readings"] += 1
        for kk in range(3):
            if valid[kk]:
                bad_run[kk] = 0
                continue
            bad_run[kk] += 1
            if not ideal and bad_run[kk] > max_bad:
                if a.encoders >> kk & 1:
                    why = f"invalid (status 0x{int(enc_status[j, kk]):02X})"
                else:
                    why = f"lost (none for SYNC {j} within {_ms(wait_until - t_left)} of it)"
                raise Abort(f"SYNC {j}: encoder {kk + 1} reading {why}")
        # ---- state estimate
        qd = [0.0, 0.0, 0.0]
        q = [0.0, 0.0, 0.0]
        for kk in range(3):
            z = unwrap.update(kk, a.counts[kk]) if valid[kk] else None
            if z is not None:
                q_meas[j, kk] = z
            q[kk], qd[kk] = est.update(kk, z)
        if ideal:
            truth_x[j] = a.truth
            x = np.array(a.truth)
        else:
            x = np.array(q + qd)
        est_x[j] = x
        rec.measured[j] = True
        if j == 0 and start_check is not None:
            refused = start_check(x)
            if refused:
                rec.start_error = refused
                raise Abort(f"SYNC 0: {refused}")
        if until is not None and until(j, x):
            rec.stopped_at = j
            break
        if j == n:
            break
        if realtime and t_meas >= deadline:
            missed_run += 1
            rec.miss[j], rec.miss_reason[j] = True, (
                MissReason.SYNC_LATE if t_left >= deadline else
                MissReason.READ_LATE if stamped and a.t_last <= w_deadline else
                MissReason.ANSWER_LATE)
            if missed_run > node.max_missed:
                raise Abort(f"SYNC {j}: {missed_run} consecutive periods without a usable answer "
                            f"in time (now: {MissReason(rec.miss_reason[j]).text}"
                            + (f"; {lateness(j, a, t_sync, w_sync, t_left, pause)})"
                               if lateness(j, a, t_sync, w_sync, t_left, pause) else ")"))
            if missed_run % HOLD_EVERY == 1:
                send_many(held)
                cnt["tx_rpdo"] += 3
                cnt["tx_hold"] += 1
            continue
        missed_run = 0
        # ---- policy
        t_call = now() if over is None else t_meas   # kernel SYNC: one clock read fewer
        try:
            u = policy(j, x)
        except Exception as exc:
            rec.exception = exc
            rec.errors.append(traceback.format_exc(limit=5))
            raise Abort(f"step {j}: policy raised {type(exc).__name__}: {exc}") from None
        t_p = now()
        rec.compute[j] = t_p - t_meas
        rec.policy[j] = t_p - t_call
        try:
            if type(u) is ndarray and u.shape == (3,):   # the common answer: no copy
                u0, u1, u2 = u.tolist()
                u0, u1, u2 = float(u0), float(u1), float(u2)
            else:
                u0, u1, u2 = (float(v) for v in np.asarray(u, dtype=float).reshape(3))
        except (TypeError, ValueError):
            raise Abort(f"step {j}: policy returned {u!r}, expected 3 torques") from None
        if not (math.isfinite(u0) and math.isfinite(u1) and math.isfinite(u2)):
            raise Abort(f"step {j}: policy returned non-finite torques [{u0}, {u1}, {u2}]")
        rec.u_policy[j] = (u0, u1, u2)
        frames = []
        permille = [0, 0, 0]
        for kk, uk in enumerate((u0, u1, u2)):
            if uk > lim:
                uk, rec.clamped[j, kk] = lim, True
            elif uk < -lim:
                uk, rec.clamped[j, kk] = -lim, True
            p = permille[kk] = codec.torque_to_permille(uk)
            rec.u[j, kk] = p * unit
            frames.append((rpdo_ids[kk], codec.encode_rpdo(CW_ENABLE_OPERATION, p)))
        if realtime and t_p >= deadline:
            rec.miss[j], rec.miss_reason[j] = True, MissReason.POLICY_LATE
            late_frames, late_permille = frames, permille
            held = frames
            rec.steps_done += 1
            continue
        rec.steps_done += 1
        latched = permille   # before the next SYNC: in its burst (lockstep) or just now
        held = frames
        if realtime:
            send_many(frames)
            cnt["tx_rpdo"] += 3
            # the kernel's SYNC judges the send by the wire's echo order: no clock read here
            # (a syscall of ~25 us in the UML guest)
            t_s = t_p if sync is not None else now()
            rec.t_sent[j] = t_s
            rec.slack[j] = deadline - t_s
            if t_s > deadline:
                rec.miss[j], rec.miss_reason[j] = True, MissReason.SEND_LATE

        else:   # sent with the next SYNC (same burst, setpoints first)
            outbox = frames
            rec.t_sent[j] = t_p
    if late_frames:   # late setpoints after the last SYNC: never applied, not sent
        rec.errors.append("setpoints of the last step were late and not sent")
