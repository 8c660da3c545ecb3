"""The controller's hot receive on a thread of its own ([wire] rx = "thread"), for one run.

The thread drains the port (recvmmsg batches; the frame hook runs there) into a queue the
loop takes frames from, so frames leave the socket buffer even while the loop computes.
The alternative, the default, is the loop draining the socket itself: in the single-CPU
UML guest the hand-over (a wake-up and the interpreter lock per batch) costs more than it
saves; `python -m can_bridge.bench realtime --rx thread` measures both.
"""
from __future__ import annotations

import threading
from collections import deque
from typing import Optional

_POLL = 0.05   # s: the thread's receive timeout, i.e. how long stop() may take


class RxThread:
    def __init__(self, port) -> None:
        self.port = port
        self._q: deque = deque()
        self._cv = threading.Condition(threading.Lock())
        self._stop = False
        self.error: Optional[BaseException] = None
        self._thread = threading.Thread(target=self._run, name="controller-rx", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        recv, q, cv = self.port.recv, self._q, self._cv
        try:
            while not self._stop:
                r = recv(_POLL)
                if r is not None:
                    with cv:
                        q.append(r)
                        cv.notify()
        except BaseException as exc:   # the loop raises it at its next receive
            self.error = exc
            with cv:
                cv.notify()

    def recv(self, timeout: Optional[float]):
        """Next (id, data) or None after `timeout` s, like Port.recv."""
        q = self._q
        if not q:
            with self._cv:
                if not q and self.error is None:
                    self._cv.wait(timeout)
        if q:
            return q.popleft()
        if self.error is not None:
            raise self.error
        return None

    def stop(self) -> None:
        self._stop = True
        self._thread.join(timeout=10 * _POLL)
