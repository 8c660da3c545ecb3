"""The AS5045 encoders of the stand-in arm: 12-bit quantisation, noise and fault hooks."""
from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

from can_bridge.wire import codec


@dataclass
class EncoderSample:
    """One AS5045 reading before it is framed; a hook may change any field."""
    joint: int          # 0..2
    angle: int          # counts 0..4095
    counter: int        # SYNC counter answered
    ocf: bool = True
    cof: bool = False
    lin: bool = False
    mag_inc: bool = False
    mag_dec: bool = False
    corrupt_parity: bool = False
    send: bool = True   # False: the frame is not sent (a lost reading)


EncoderHook = Callable[[int, EncoderSample], Optional[EncoderSample]]


class Encoders:
    """12-bit quantisation of the joint angles, with noise and fault-injection hooks."""

    def __init__(self, offsets: Sequence[float] | None = None, noise_std: float = 0.0,
                 seed: int | None = None) -> None:
        self.offsets = list(offsets) if offsets is not None else [0.0, 0.0, 0.0]
        self.noise_std = float(noise_std)
        self.rng = random.Random(seed)
        self.hook: Optional[EncoderHook] = None

    def frames(self, k: int, q: Sequence[float], counter: int) -> list[Optional[bytes]]:
        out: list[Optional[bytes]] = []
        noise, hook, offs = self.noise_std, self.hook, self.offsets
        for i in range(3):
            qi = q[i] + (self.rng.gauss(0.0, noise) if noise > 0.0 else 0.0)
            angle = codec.angle_to_counts(qi, offs[i])
            if hook is None:
                out.append(codec.encoder_frame(angle, counter))
                continue
            s = hook(k, EncoderSample(i, angle, counter))
            if s is None or not s.send:
                out.append(None)
                continue
            w = codec.ssi_word(s.angle, s.ocf, s.cof, s.lin, s.mag_inc, s.mag_dec)
            if s.corrupt_parity:
                w ^= codec.PARITY
            out.append(codec.encode_encoder(w, s.counter & 0xFF))
        return out
