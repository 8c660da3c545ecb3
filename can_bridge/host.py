"""The host's share of real time: scheduling, CPU placement, memory, the garbage collector.

A run's hot path must not wait for the host: the loop thread and a stand-in process each
get a CPU of their own where there are two or more (`place`), their memory locked where
the limits allow (`lock_memory`: no page-out mid-trial), the objects of the set-up frozen
out of the collector's reach (`freeze_heap`; collections are off during a run anyway). A
stand-in plant asks for SCHED_FIFO where it may (Scheduling.AUTO): on one CPU a device that
is woken by SYNC then runs at once, as hardware would, ahead of the polling controller.
Every call here is best effort: what the host refuses is reported, never fatal.
"""
from __future__ import annotations

import gc
import os

from can_bridge.wire.settings import Scheduling
from plants.errors import UserError


def set_scheduling(policy: str) -> None:
    """Scheduling policy of this process (inherited by processes it starts).

    "default" leaves it alone. "batch" selects SCHED_BATCH: a task woken by a frame does
    not preempt the running one, so a burst sent with one sendmmsg is received with one
    recvmmsg instead of a context switch per frame. It pays on a single CPU (the UML
    guest: ~400 -> ~280 us per lockstep step) and costs wake-up latency on a loaded
    multi-core host. "fifo" selects SCHED_FIFO at priority FIFO_PRIORITY (root, or
    CAP_SYS_NICE): equal-priority tasks do not preempt each other either, and nothing of
    normal priority delays them; for the kernel's SYNC (its loop blocks, it never spins:
    the loop's own SYNC producer spins `spin` s per period, which a FIFO plant on the same
    CPU waits out)."""
    try:
        policy = Scheduling(policy)
    except ValueError:
        raise UserError(f"scheduling policy {policy!r}: expected one of "
                        + ", ".join(s.value for s in Scheduling)) from None
    if policy == Scheduling.DEFAULT:
        return
    fifo = policy in (Scheduling.FIFO, Scheduling.AUTO)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO if fifo else os.SCHED_BATCH,
                              os.sched_param(FIFO_PRIORITY if fifo else 0))
    except (AttributeError, OSError) as exc:
        if policy == Scheduling.AUTO:
            return          # not permitted here: the default policy
        raise UserError(f"cannot select SCHED_{policy.value.upper()}: {exc}") from None


FIFO_PRIORITY = 10   # above every normal task, below the kernel's threaded interrupts (50)


def thread_scheduling(policy: str):
    """`set_scheduling` for the calling thread alone (Linux schedules threads: the process's
    other threads keep theirs); returns the function that restores the thread's policy."""
    old = os.sched_getscheduler(0), os.sched_getparam(0)
    set_scheduling(policy)

    def restore() -> None:
        try:
            os.sched_setscheduler(0, *old)
        except OSError:
            pass
    return restore


def cpus() -> list[int]:
    """The CPUs this process may run on."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return []


def place(role: str) -> int | None:
    """Pin the calling thread (Linux: only it) to the CPU of its role where there are two or
    more: "device" (a stand-in plant process) on the first, "loop" (the controller's run)
    on the last; returns the CPU, or None (one CPU, or not permitted)."""
    mine = cpus()
    if len(mine) < 2:
        return None
    cpu = mine[0] if role == "device" else mine[-1]
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError:
        return None
    return cpu


def unplace(saved: list[int]) -> None:
    try:
        if saved:
            os.sched_setaffinity(0, set(saved))
    except OSError:
        pass


_locked = [False]


def lock_memory() -> bool:
    """mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) once, where the memory-lock limit
    allows it (root, or RLIMIT_MEMLOCK unlimited): a page that must come back from swap
    mid-trial is a deadline miss. ONFAULT: pages are locked as they are touched, nothing is
    faulted in ahead (no RSS jump to the size of every mapping). True if locked."""
    if _locked[0]:
        return True
    try:
        import ctypes
        import resource
        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        if soft != resource.RLIM_INFINITY and os.geteuid() != 0:
            return False
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(1 | 2 | 4) != 0:     # MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT
            return False
    except (OSError, AttributeError, ValueError):
        return False
    _locked[0] = True
    return True


def freeze_heap() -> None:
    """Collect once, then move everything alive into the permanent generation: the set-up's
    objects are never scanned again (a full collection between trials stays short)."""
    gc.collect()
    gc.freeze()
