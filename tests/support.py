"""Helpers the tests share (on the path through pytest's `pythonpath = ["tests"]`)."""
from __future__ import annotations

import time


def wait_for(cond, timeout: float = 10.0, poll: float = 0.002) -> bool:
    """Whether `cond()` came true within `timeout` s. Generous: it returns as soon as cond
    holds, and a loaded host is slow."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll)
    return cond()


def when_still(read, quiet: float = 0.5, timeout: float = 30.0, poll: float = 0.1):
    """read() once its value has stopped changing for `quiet` s (at most `timeout` s): a
    count a paused guest may still be catching up on (a plant draining its receive buffer)."""
    last, since, end = read(), time.monotonic(), time.monotonic() + timeout
    while time.monotonic() < end:
        time.sleep(poll)
        now = read()
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet:
            break
    return last
