"""Witnesses of real time on SocketCAN, independent of the controller and the plant.

`Witness(channel, ids)`: a raw socket of its own keeps every frame with those identifiers
(default: SYNC) with the kernel's receive timestamp, in a receive buffer large enough for a
whole run, read afterwards (so nothing runs beside the loop while it is measured):
`take()` -> [(time, id, data)]; `sync_times(frames)` -> (times, counters) of the SYNCs.

`python -m can_bridge.rt_probe [--seconds S] [--busy] [--json]`: the host's own pauses.
A thread at the top SCHED_FIFO priority (where permitted) sleeps to absolute 1 ms deadlines
(clock_nanosleep, TIMER_ABSTIME) and records how late it woke: it preempts the controller
and the plant, so its lateness is what neither could avoid (a guest descheduled by its
host, timer latency, a kernel section that does not yield). `--busy` instead spins on the
clock and records every gap (> 20 us) between two reads: time the process did not run.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import os
import socket
import struct
import sys
import threading
import time
from typing import Optional

import numpy as np

from can_bridge.wire import codec

_TIMESPEC = struct.Struct("@ll")
_FRAME = struct.Struct("=IB3x8s")
CLOCK_MONOTONIC, TIMER_ABSTIME = 1, 1
SO_RCVBUFFORCE, SO_TIMESTAMPNS = 33, 35


class Witness:
    """Every frame with one of `ids` on `channel` from now on (see the module docstring)."""

    def __init__(self, channel: str, ids=(codec.SYNC_ID,), rcvbuf: int = 1 << 26) -> None:
        s = self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        try:
            s.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, rcvbuf)   # beyond rmem_max: root
        except OSError:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER,
                     b"".join(struct.pack("=II", i, 0x7FF) for i in ids))
        s.bind((channel,))
        s.setblocking(False)

    def take(self) -> list[tuple[float, int, bytes]]:
        """(kernel receive time [s since the epoch], id, data) of each frame so far."""
        out = []
        while True:
            try:
                frame, anc, _flags, _addr = self.sock.recvmsg(16, 64)
            except BlockingIOError:
                return out
            t = 0.0
            for level, kind, cdata in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = _TIMESPEC.unpack_from(cdata)
                    t = sec + nsec * 1e-9
            can_id, dlc, data = _FRAME.unpack(frame)
            out.append((t, can_id, data[:dlc]))

    def close(self) -> None:
        self.sock.close()


def sync_times(frames) -> tuple[np.ndarray, np.ndarray]:
    """(times, counters) of the SYNC frames among `frames` (counter -1: a SYNC without one)."""
    sync = [(t, d[0] if d else -1) for t, i, d in frames if i == codec.SYNC_ID]
    return (np.asarray([t for t, _ in sync], dtype=float),
            np.asarray([c for _, c in sync], dtype=int))


def _fifo(priority: Optional[int] = None) -> bool:
    try:
        p = os.sched_get_priority_max(os.SCHED_FIFO) if priority is None else priority
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(p))
        return True
    except (AttributeError, OSError):
        return False


def sleeper(seconds: float, period: float = 1e-3) -> dict:
    """Lateness of absolute-deadline wake-ups, from a SCHED_FIFO thread where permitted."""
    out: dict = {}

    def run():
        libc = ctypes.CDLL(None, use_errno=True)
        ts = (ctypes.c_long * 2)()
        out["fifo"] = _fifo()
        n = int(round(seconds / period))
        late = np.empty(n)
        t0 = time.monotonic() + 0.01
        for j in range(n):
            target = t0 + j * period
            ts[0] = int(target)
            ts[1] = int((target - int(target)) * 1e9)
            libc.clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ts, None)
            late[j] = time.monotonic() - target
        out["t0"], out["late"] = t0, late

    t = threading.Thread(target=run)   # the policy applies to this thread alone
    t.start()
    t.join()
    return out


def busy(seconds: float, gap: float = 20e-6) -> dict:
    """Gaps longer than `gap` between consecutive clock reads of a spinning process."""
    now = time.perf_counter
    gaps, at = [], []
    t = now()
    end = t + seconds
    reads = 0
    while t < end:
        t2 = now()
        reads += 1
        if t2 - t > gap:
            gaps.append(t2 - t)
            at.append(t)
        t = t2
    return {"gaps": np.asarray(gaps), "at": np.asarray(at), "reads_per_s": reads / seconds}


def summary(a: np.ndarray, seconds: float) -> dict:
    """p50 / p90 / p99 / p99.9 / max (us) and how often it exceeded 50 us .. 1 ms (per s)."""
    if not len(a):
        return {"n": 0}
    out = {"n": int(len(a))}
    for name, p in (("p50", 50), ("p90", 90), ("p99", 99), ("p99.9", 99.9)):
        out[name + "_us"] = round(float(np.percentile(a, p)) * 1e6, 1)
    out["max_us"] = round(float(a.max()) * 1e6, 1)
    out["per_s_over"] = {f"{int(x * 1e6)}us": round(float(np.sum(a > x)) / seconds, 2)
                         for x in (50e-6, 100e-6, 200e-6, 500e-6, 1e-3)}
    return out


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m can_bridge.rt_probe", description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--busy", action="store_true", help="spin and record clock gaps instead")
    p.add_argument("--raw", metavar="FILE", help="also save the samples (.npz: late/t0 or gaps/at)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if not args.seconds > 0:
        p.error(f"--seconds {args.seconds!r}: expected a positive number")
    if args.busy:
        r = busy(args.seconds)
        res = {"probe": "busy", "reads_per_s": round(r["reads_per_s"]),
               "gaps": summary(r["gaps"], args.seconds),
               "lost_pct": round(float(r["gaps"].sum()) / args.seconds * 100, 2)}
        arrays = {"gaps": r["gaps"], "at": r["at"]}
    else:
        r = sleeper(args.seconds)
        res = {"probe": "sleeper", "sched_fifo": r["fifo"], "lateness": summary(r["late"], args.seconds)}
        arrays = {"late": r["late"], "t0": np.asarray(r["t0"])}
    if args.raw:
        np.savez(args.raw, **arrays)
    print(json.dumps(res, indent=None if args.json else 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
