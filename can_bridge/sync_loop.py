"""The controller's SYNC loop: one trial of n steps on the hot path (see controller_node).

For j = 0..n: send SYNC j (lockstep: in one burst after step j-1's setpoints; real time on
SocketCAN: the kernel sends it and the step waits for it, see kernel_sync), collect the
answer (encoder frames carrying the SYNC counter, bench truth, the drives' TPDOs, which
close the burst), judge it, estimate x_j, call the policy, clamp, encode and send (or
queue for the next burst). A fault raises `Abort`; the caller makes the drives safe. Besides the answer itself, every
step checks that each drive applied a torque the controller commanded: its torque actual
must equal (within `torque_tolerance` per mille) the setpoint latched at this SYNC or at
the one before (CST drives apply a setpoint one cycle later), or, rarely, one of the last
RECENT: lost RPDOs make a drive hold an older one until its RPDO watchdog fires. No
internal-limit bit may show in the statusword; anything else is a rogue torque.
Per-frame work is kept to dictionary look-ups and struct unpacking: this is the 1 kHz path.
"""
from __future__ import annotations

import math
import time
import traceback

import numpy as np

from collections import deque

from can_bridge import codec
from can_bridge.bus import ERROR_FRAME
from can_bridge.cia402 import (CW_ENABLE_OPERATION, SW_INTERNAL_LIMIT, is_fault,
                               is_operation_enabled)
from can_bridge.record import MissReason, RunRecord
from can_bridge.settings import Sensing, Timing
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


class Abort(Exception):
    """A fault that ends the run: the message says which step and why; `node` names a
    drive whose EMCY explains it (looked up after the drives are safe)."""

    def __init__(self, message: str, node: int | None = None):
        super().__init__(message)
        self.node = node


class Answer:
    """What arrived for one SYNC."""

    __slots__ = ("encoders", "drives", "truth_mask", "fresh", "counts", "valid", "truth",
                 "complete", "torque")

    def __init__(self) -> None:
        self.encoders = self.drives = self.truth_mask = 0   # bit masks of joints heard
        self.torque = [0, 0, 0]  # torque actual, per mille
        self.fresh = False      # an encoder frame answering this SYNC has arrived
        self.counts = [-1, -1, -1]
        self.valid = [False, False, False]
        self.truth = [math.nan] * 6
        self.complete = False

    def missing(self) -> list[str]:
        out = [f"drive {k + 1}" for k in range(3) if not self.drives >> k & 1]
        return out + [f"encoder {k + 1}" for k in range(3) if not self.encoders >> k & 1]


def run_loop(node, policy, n: int, timing: Timing, rec: RunRecord, est, unwrap, cnt: dict,
             sync=None) -> None:
    """The loop (see the module docstring); `node` is the ControllerNode (settings, port).
    `sync`: real time with SYNC from the kernel (can_bridge.kernel_sync.KernelSync, started):
    each step waits for its SYNC on the wire, setpoints go through it."""
    port = node.port
    send, recv, send_many = port.send, port.recv, port.send_many
    if sync is not None:
        recv, send_many = sync.recv, sync.send_many
    now = time.perf_counter
    T = node.period
    realtime = timing == Timing.REALTIME
    ideal = node.sensing == Sensing.IDEAL
    ndarray = np.ndarray
    encoder_of = {fid: i for i, fid in enumerate(codec.ENCODER_IDS)}
    drive_of = {fid: i for i, fid in enumerate(codec.DRIVE_TPDO_IDS)}
    truth_of = {fid: i for i, fid in enumerate(codec.TRUTH_IDS)}
    rpdo_ids = codec.DRIVE_RPDO_IDS
    encoder_fields, decode_tpdo, decode_truth = (codec.encoder_fields, codec.decode_tpdo,
                                                 codec.decode_truth)

    def bad_length(j, fid, data):   # off the hot path: only for malformed frames
        cnt["rx_bad_length"] += 1
        if len(rec.errors) < 50:
            rec.errors.append(f"SYNC {j}: CAN frame 0x{fid:03X} with {len(data)} data bytes ignored")

    unit, lim = codec.TORQUE_UNIT, TORQUE_LIMIT
    max_bad = node.max_bad_readings
    bad_run = [0, 0, 0]     # consecutive unusable readings per encoder
    missed_run = 0          # consecutive periods without a complete answer (real time)
    late_frames: list[tuple[int, bytes]] = []   # real time: setpoints that missed their slot
    late_permille = [0, 0, 0]
    outbox: list[tuple[int, bytes]] = []        # lockstep: setpoints for the next burst
    est_x, q_meas, enc_raw, enc_status, enc_valid = (rec.x, rec.q_meas, rec.enc_raw,
                                                     rec.enc_status, rec.enc_valid)
    statusword, torque_actual, truth_x = rec.statusword, rec.torque_actual, rec.truth_x
    spin = node.spin
    step_timeout = node.measure_timeout
    tol = node.torque_tolerance
    latched = [0, 0, 0]         # per mille the drives hold: the last setpoints sent
    latched_now = latched_before = (0, 0, 0)   # ... when SYNC j and SYNC j-1 left
    recent = deque([(0, 0, 0)], maxlen=getattr(node, "rpdo_timeout", RECENT))  # ... since the RPDO watchdog
    t0 = now() + (2 * T if realtime else 0.0)
    rec.t0 = t0
    next_yield = t0 + YIELD_EVERY
    for j in range(n + 1):
        c = j % codec.SYNC_COUNTER_MAX + 1
        if sync is not None:    # the kernel sent SYNC j: when it was on the wire
            t_sync = sync.wait(j)
        elif realtime:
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
            if t_sync >= next_yield:
                time.sleep(YIELD_S)
                t_sync = now()
                next_yield = t_sync + YIELD_EVERY
        if outbox:   # lockstep: this step's setpoints, then the SYNC, in one burst
            outbox.append((codec.SYNC_ID, bytes((c,))))
            send_many(outbox)
            cnt["tx_rpdo"] += len(outbox) - 1
            outbox = []
        elif sync is None:
            send(codec.SYNC_ID, bytes((c,)))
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
        # ---- collect the answer to SYNC j, by this step's own deadline: frames it does not
        # need (stale readings, strangers) never extend it
        deadline = t0 + (j + 1) * T if realtime else t_sync + step_timeout
        if sync is not None:
            deadline = sync.deadline
        span = T if realtime else step_timeout
        left = deadline - t_sync
        a = Answer()
        while True:
            if left <= 0:
                break
            tmo = span   # power-of-two fractions: the socket timeout rarely changes
            while tmo > left and tmo > span / 64:
                tmo *= 0.5
            r = recv(tmo)
            if r is None:
                left = deadline - now()
                continue
            if not realtime:
                left = deadline - now()
            fid, data = r
            i = encoder_of.get(fid)
            if i is not None:
                if len(data) != 4:
                    bad_length(j, fid, data)
                    continue
                angle, status, ok, counter = encoder_fields(data)
                if counter != c:
                    cnt["rx_stale"] += 1
                    continue
                a.fresh = True
                cnt["rx_encoder"] += 1
                a.encoders |= 1 << i
                a.counts[i] = angle
                a.valid[i] = ok
                enc_raw[j, i] = angle
                enc_status[j, i] = status
                enc_valid[j, i] = ok
                continue
            i = drive_of.get(fid)
            if i is not None:
                if len(data) != 4:
                    bad_length(j, fid, data)
                    continue
                if not a.fresh:   # drive frames close a burst: an older SYNC's
                    cnt["rx_stale"] += 1
                    continue
                sw, ta = decode_tpdo(data)
                cnt["rx_tpdo"] += 1
                statusword[j, i] = sw
                torque_actual[j, i] = ta * unit
                a.torque[i] = ta
                a.drives |= 1 << i
                if a.drives == 7:
                    a.complete = True
                    break
                continue
            i = truth_of.get(fid)
            if i is not None:
                if len(data) != 8:
                    bad_length(j, fid, data)
                    continue
                if not a.fresh:
                    cnt["rx_stale"] += 1
                    continue
                a.truth[i], a.truth[3 + i] = decode_truth(data)
                cnt["rx_truth"] += 1
                a.truth_mask |= 1 << i
                continue
            if fid == ERROR_FRAME:
                cnt["rx_error_frames"] += 1
            else:
                cnt["rx_bad_id"] += 1
                if len(rec.errors) < 50:
                    rec.errors.append(f"SYNC {j}: unexpected CAN frame 0x{fid:03X} ignored")
        t_meas = now()
        # ---- judge the answer
        if not a.complete:
            if not realtime:
                raise Abort(f"SYNC {j}: no complete answer within {step_timeout:g} s "
                            f"(missing: {', '.join(a.missing())})")
            missed_run += 1
            if j < n:
                rec.miss[j], rec.miss_reason[j] = True, MissReason.NO_ANSWER
            for k in range(3):      # the estimator still lives through this period
                est.update(k, None)
            if missed_run > node.max_missed:
                raise Abort(f"SYNC {j}: {missed_run} consecutive periods without a complete "
                            f"answer (missing: {', '.join(a.missing())})")
            continue
        missed_run = 0
        rec.t_meas[j] = t_meas
        for k in range(3):
            st = int(statusword[j, k])
            if st & 0x6F != SW_OPERATION_ENABLED:     # is_operation_enabled, inlined
                if is_fault(st):
                    raise Abort(f"SYNC {j}: drive {k + 1} in Fault (statusword 0x{st:04X})",
                                node=codec.DRIVE_NODES[k])
                raise Abort(f"SYNC {j}: drive {k + 1} not in Operation enabled "
                            f"(statusword 0x{st:04X})")
            ta = a.torque[k]
            if (abs(ta - latched_now[k]) > tol and abs(ta - latched_before[k]) > tol
                    and all(abs(ta - old[k]) > tol for old in recent)):
                raise Abort(f"SYNC {j}: drive {k + 1} applies {ta} per mille, commanded "
                            f"{latched_now[k]} (rogue torque: a setpoint the controller did not send?)")
            if st & SW_INTERNAL_LIMIT:
                raise Abort(f"SYNC {j}: drive {k + 1} limits the torque (statusword 0x{st:04X}: "
                            "internal limit active; max torque 0x6072 changed?)")
        valid = a.valid
        for k in range(3):
            if not a.encoders >> k & 1:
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
                why = ("lost" if not a.encoders >> k & 1 else
                       f"invalid (status 0x{int(enc_status[j, k]):02X})")
                raise Abort(f"SYNC {j}: encoder {k + 1} reading {why}")
        # ---- state estimate
        qd = [0.0, 0.0, 0.0]
        q = [0.0, 0.0, 0.0]
        for k in range(3):
            z = unwrap.update(k, a.counts[k]) if valid[k] else None
            if z is not None:
                q_meas[j, k] = z
            q[k], qd[k] = est.update(k, z)
        if ideal:
            if a.truth_mask != 7:
                if realtime:
                    missed_run += 1
                    if j < n:
                        rec.miss[j], rec.miss_reason[j] = True, MissReason.NO_TRUTH
                    continue
                raise Abort(f"SYNC {j}: bench truth frames missing (ideal sensing)")
            truth_x[j] = a.truth
            x = np.array(a.truth)
        else:
            x = np.array(q + qd)
        est_x[j] = x
        rec.measured[j] = True
        if j == n:
            break
        if realtime and t_meas >= deadline:
            rec.miss[j], rec.miss_reason[j] = True, MissReason.ANSWER_LATE
            continue
        # ---- policy
        t_call = now()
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
        for k, uk in enumerate((u0, u1, u2)):
            if uk > lim:
                uk, rec.clamped[j, k] = lim, True
            elif uk < -lim:
                uk, rec.clamped[j, k] = -lim, True
            p = permille[k] = codec.torque_to_permille(uk)
            rec.u[j, k] = p * unit
            frames.append((rpdo_ids[k], codec.encode_rpdo(CW_ENABLE_OPERATION, p)))
        if realtime and t_p >= deadline:
            rec.miss[j], rec.miss_reason[j] = True, MissReason.POLICY_LATE
            late_frames, late_permille = frames, permille
            rec.steps_done += 1
            continue
        rec.steps_done += 1
        latched = permille   # before the next SYNC: in its burst (lockstep) or just now
        if realtime:
            send_many(frames)
            cnt["tx_rpdo"] += 3
            t_s = now()
            rec.t_sent[j] = t_s
            rec.slack[j] = deadline - t_s
            if t_s > deadline:
                rec.miss[j], rec.miss_reason[j] = True, MissReason.SEND_LATE
        else:   # sent with the next SYNC (same burst, setpoints first)
            outbox = frames
            rec.t_sent[j] = t_p
    if late_frames:   # late setpoints after the last SYNC: never applied, not sent
        rec.errors.append("setpoints of the last step were late and not sent")
