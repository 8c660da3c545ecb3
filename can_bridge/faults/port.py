"""The wire faults: the plant node's hot-path port with the faults between it and the bus.
SYNC and RPDO1 are faulted on their way into the plant (`recv`), the plant's answer on its
way out (`send_many`). What a fault does to a frame is its kind's `frame` hook; this file
only routes frames and keeps what is held back."""
from __future__ import annotations

import collections

from can_bridge.faults.spec import RX_IDS
from can_bridge.wire import codec


class Frame:
    """A frame on its way through the faults of its id (the kinds' `frame` hook edits it)."""

    __slots__ = ("fid", "data", "copies", "reorder")

    def __init__(self, fid: int, data: bytes) -> None:
        self.fid, self.data, self.copies, self.reorder = fid, data, 1, False


class FaultyPort:
    """The Port interface around the plant node's port (see the module docstring)."""

    def __init__(self, inner, layer) -> None:
        self.inner = inner
        self.bus = inner.bus
        self.layer = layer
        self._rx: dict[int, list] = {}       # id -> faults with a frame hook, into the plant
        self._tx: dict[int, list] = {}       # ... out of the plant
        self._incoming = [a for a in layer.wire if a.kind.incoming]   # every frame in
        self._answer = [a for a in layer.wire if a.kind.answer]       # once per answer
        for a in layer.wire:
            if a.kind.frame:
                for fid in a.what:
                    (self._rx if fid in RX_IDS else self._tx).setdefault(fid, []).append(a)
        for fid in (RX_IDS if self._incoming else ()) + (codec.SYNC_ID,):
            self._rx.setdefault(fid, [])     # SYNCs are counted whatever is faulted
        self._ready: collections.deque = collections.deque()   # rx frames to hand out first
        self._held_rx: list = []     # (release step, id, data)
        self._held_tx: list = []
        self._reorder_rx = None
        self._step = -1

    # the Port interface
    @property
    def tx(self):
        return self.inner.tx

    @property
    def rx(self):
        return self.inner.rx

    @property
    def error_frames(self):
        return self.inner.error_frames

    @property
    def on_frame(self):
        return self.inner.on_frame

    @on_frame.setter
    def on_frame(self, hook):
        self.inner.on_frame = hook

    def drain(self) -> int:
        n = 0
        while self.recv(0.0) is not None:
            n += 1
        return n

    def new_trial(self) -> None:
        # frames still held belong to the trial that ended: lost (a delayed frame does not
        # survive a reset and a re-enable)
        self._held_rx, self._held_tx, self._reorder_rx = [], [], None
        self._ready.clear()

    # what the kinds' hooks may do besides editing the frame
    def hold(self, f: Frame, periods: int, rx: bool) -> None:
        """Deliver the frame `periods` SYNCs later."""
        (self._held_rx if rx else self._held_tx).append((self._step + periods, f.fid, f.data))

    def error_frames_out(self, ids, n: int) -> None:
        """n error frames per id, ahead of the answer (the virtual bus carries them)."""
        import can
        for _ in range(n):
            for fid in ids:
                self.bus.send(can.Message(arbitration_id=fid, is_error_frame=True,
                                          is_extended_id=False, dlc=0))

    # ---- into the plant
    def recv(self, timeout):
        if self._ready:
            return self._ready.popleft()
        r = self.inner.recv(timeout)
        if r is None:
            if self._reorder_rx is not None:   # nothing came after it: it goes now
                r, self._reorder_rx = self._reorder_rx, None
                return r
            return None
        fid, data = r
        faults = self._rx.get(fid)
        if faults is None:
            return self._after_reorder(r)
        layer = self.layer
        sync = fid == codec.SYNC_ID
        due = None
        if sync:
            step = layer.on_sync()
            if self._held_rx:
                due = [h for h in self._held_rx if h[0] <= step]
                if due:
                    self._held_rx = [h for h in self._held_rx if h[0] > step]
        else:
            step = layer.step
        trial = layer.trial
        for a in self._incoming:
            if a.kind.incoming(a, self, fid, data, sync, trial, step):
                return None
        out = self._apply(faults, fid, data, trial, step, rx=True)
        if sync and due:   # released after the SYNC that makes them due
            self._ready.extend((h[1], h[2]) for h in due)
        if not out:
            return self._ready.popleft() if self._ready else None
        first, *rest = out
        if rest:
            self._ready.extendleft(reversed(rest))
        return self._after_reorder(first)

    def _after_reorder(self, r):
        if self._reorder_rx is not None:
            self._ready.appendleft(self._reorder_rx)   # the held frame after this one
            self._reorder_rx = None
        return r

    def _apply(self, faults, fid, data, trial, step, rx: bool) -> list:
        """The frame after the faults on its id: [] if dropped or held, copies otherwise."""
        f = None
        self._step = step
        for a in faults:
            if a.fires(trial, step):
                f = f or Frame(fid, data)
                if not a.kind.frame(a, f, self, rx):
                    return []
        if f is None:
            return [(fid, data)]
        frames = [(f.fid, f.data)] * f.copies
        if f.reorder:
            if rx:
                self._reorder_rx = frames[-1]
                return frames[:-1]
            return [("reorder", frames)]
        return frames

    # ---- out of the plant
    def send_many(self, frames) -> None:
        layer = self.layer
        trial, step = layer.trial, layer.step
        out: list = []
        if self._held_tx:
            due = [h for h in self._held_tx if h[0] <= step]
            if due:
                self._held_tx = [h for h in self._held_tx if h[0] > step]
                out += [(h[1], h[2]) for h in due]
        for a in self._answer:
            if a.kind.answer(a, self, len(frames) + len(out), trial, step):
                return
        tx = self._tx
        swap = None
        for fid, data in frames:
            faults = tx.get(fid)
            got = [(fid, data)] if faults is None else self._apply(faults, fid, data, trial, step, rx=False)
            for g in got:
                if g[0] == "reorder":
                    rest = g[1]
                    out += rest[:-1]
                    swap = (swap or []) + [rest[-1]]
                    continue
                out.append(g)
                if swap is not None:   # the swapped frame goes after this one
                    out += swap
                    swap = None
        if swap:
            out += swap
        if out:
            self.inner.send_many(out)

    def send(self, arb_id: int, data: bytes) -> None:
        self.send_many([(arb_id, data)])
