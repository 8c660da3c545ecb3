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
