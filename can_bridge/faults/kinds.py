"""Every fault kind: one class each, its rules and its own hooks (see spec.Kind). A new kind
is one more class here with `@register`; the port and the layer call whatever hooks it has.

Hooks get the fault at run time `a` (a.spec, a.what = the resolved target, a.rng, a.fires)
and the layer that records (`layer.record(a, action, ...)`).
"""
from __future__ import annotations

import math
import time

from can_bridge.device.cia402 import State
from can_bridge.faults.spec import Kind, fixed, frame_ids, register, units
from can_bridge.wire import codec
from plants.errors import UserError
from plants.kinded import bool_rule, number_rule, one_of_rule
from plants.params import PARAMETER_NAMES


def _param_name(v):
    if v not in PARAMETER_NAMES:
        raise ValueError(f"expected an arm parameter ({', '.join(PARAMETER_NAMES)}), got {v!r}")
    return v


# ---------------------------------------------------------------------------- the wire

class WireKind(Kind):
    """Frames on the target's ids, faulted by FaultyPort (into the plant: SYNC, RPDO1; out:
    the answer)."""
    layer = "wire"
    example_target = "encoder1 or 0x191"

    def resolve(self, target):
        return frame_ids(target)


@register
class Drop(WireKind):
    name, doc = "drop", "the frame is lost"

    def frame(self, a, f, port, rx):
        port.layer.record(a, "dropped", f.fid, f.data)
        return False


@register
class SyncLoss(Drop):
    name, default_target, doc = "sync_loss", "sync", "SYNC lost (drop on the SYNC id)"


@register
class Delay(WireKind):
    name = "delay"
    doc = ("held for `periods` SYNCs (+ uniform 0..`jitter` more), then delivered: into the plant "
           "after that SYNC, out of the plant ahead of that answer")
    params = {"periods": (1, number_rule(1, integer=True)), "jitter": (0, number_rule(0, integer=True))}

    def frame(self, a, f, port, rx):
        s = a.spec
        d = s.param("periods") + (a.rng.randint(0, s.param("jitter")) if s.param("jitter") else 0)
        port.hold(f, d, rx)
        port.layer.record(a, "delayed", f.fid, f.data, value=d, detail=f"{d} periods")
        return False


@register
class Duplicate(WireKind):
    name, doc = "duplicate", "delivered `copies` more times"
    params = {"copies": (1, number_rule(1, integer=True))}

    def frame(self, a, f, port, rx):
        f.copies += a.spec.param("copies")
        port.layer.record(a, "duplicated", f.fid, f.data, value=a.spec.param("copies"))
        return True


@register
class Reorder(WireKind):
    name, doc = "reorder", "swapped with the frame after it (same direction)"

    def frame(self, a, f, port, rx):
        f.reorder = True
        port.layer.record(a, "reordered", f.fid, f.data)
        return True


@register
class Corrupt(WireKind):
    name = "corrupt"
    doc = ("`bits` random bit flips in the data, or bit number `bit`, and/or a wrong length `dlc` "
           "(cut, or padded with zeros)")
    params = {"bits": (None, number_rule(1, 64, integer=True)), "bit": (None, number_rule(0, 63, integer=True)),
              "dlc": (None, number_rule(0, 8, integer=True))}

    def check(self, params, where):
        if not any(n in params for n in ("bits", "bit", "dlc")):
            params["bits"] = 1
        return params

    def frame(self, a, f, port, rx):
        s = a.spec
        before = f.data
        b = bytearray(before)
        bit, bits, dlc = s.param("bit"), s.param("bits"), s.param("dlc")
        if bit is not None and bit < 8 * len(b):
            b[bit // 8] ^= 1 << (bit % 8)
        if bits and b:
            for k in a.rng.sample(range(8 * len(b)), min(bits, 8 * len(b))):
                b[k // 8] ^= 1 << (k % 8)
        if dlc is not None:
            b = b[:dlc] + bytes(max(0, dlc - len(b)))
        f.data = bytes(b)
        port.layer.record(a, "corrupted", f.fid, f.data,
                          detail=f"{before.hex()} -> {f.data.hex()} (dlc {len(before)} -> {len(f.data)})")
        return True


@register
class SyncJitter(WireKind):
    name, default_target = "sync_jitter", "sync"
    doc = "the SYNC reaches the plant late: uniform in [`min`, `max`] s (the plant thread waits)"
    params = {"max": (None, number_rule(0.0, 10.0, lo_open=True)), "min": (0.0, number_rule(0.0, 10.0))}
    need_one = ("max",)

    def check(self, params, where):
        params = super().check(params, where)
        if params.get("min", 0.0) > params["max"]:
            raise UserError(f"{where} min: more than max")
        return params

    def frame(self, a, f, port, rx):
        lo, hi = a.spec.param("min"), a.spec.param("max")
        wait = lo + (hi - lo) * a.rng.random()
        port.layer.record(a, "late", f.fid, f.data, value=wait, detail=f"{wait * 1e3:.3f} ms")
        time.sleep(wait)     # the injected delay: the plant thread waits
        return True


@register
class ErrorFrame(WireKind):
    name, default_target = "error_frame", "encoder1"
    doc = "`n` error frames ahead of the plant's answer, carrying the target's id (virtual bus)"
    params = {"n": (1, number_rule(1, 100, integer=True))}
    virtual_only = True

    def answer(self, a, port, n_frames, trial, step):
        if not a.fires(trial, step):
            return False
        n = a.spec.param("n")
        port.error_frames_out(a.what, n)
        port.layer.record(a, "error_frame", a.what[0], value=n * len(a.what),
                          detail=f"{n * len(a.what)} error frames")
        return False


@register
class BusOff(WireKind):
    name, default_target = "bus_off", "plant"
    doc = "the plant's CAN controller is bus-off: no hot-path frame in or out"

    def resolve(self, target):
        return fixed(target, "plant")

    def incoming(self, a, port, fid, data, sync, trial, step):
        if not a.fires(trial, step):
            return False
        port.layer.record(a, "bus_off", fid, data, detail="frame into the plant lost")
        return True

    def answer(self, a, port, n_frames, trial, step):
        if not a.fires(trial, step):
            return False
        port.layer.record(a, "bus_off", detail=f"{n_frames} frames out of the plant lost")
        return True


# ---------------------------------------------------------------------------- the encoders

class EncoderKind(Kind):
    """The AS5045 reading before it is framed (Encoders.hook)."""
    layer, default_target, example_target = "encoder", "encoder", "encoder1"

    def resolve(self, target):
        return units(target, "encoder")


@register
class Stale(EncoderKind):
    name, doc = "stale", "the reading repeats the previous SYNC counter"

    def encoder(self, a, s, layer):
        s.counter = (s.counter - 2) % codec.SYNC_COUNTER_MAX + 1
        layer.record(a, "stale", value=s.counter, detail=f"encoder {s.joint + 1}: counter {s.counter}")


_STATUS_BITS = ("ocf", "cof", "lin", "mag_inc", "mag_dec")


@register
class Status(EncoderKind):
    name, doc = "status", "status bits of the AS5045 word set as given"
    params = {b: (None, bool_rule) for b in _STATUS_BITS}
    need_one = _STATUS_BITS

    def encoder(self, a, s, layer):
        bits = []
        for b in _STATUS_BITS:
            v = a.spec.params.get(b)
            if v is not None:
                setattr(s, b, v)
                bits.append(f"{b}={int(v)}")
        layer.record(a, "status", detail=f"encoder {s.joint + 1}: " + " ".join(bits))


@register
class Parity(EncoderKind):
    name, doc = "parity", "the parity bit is wrong"

    def encoder(self, a, s, layer):
        s.corrupt_parity = True
        layer.record(a, "parity", detail=f"encoder {s.joint + 1}")


class AngleKind(EncoderKind):
    """A changed angle, recorded with its change in counts."""
    def encoder(self, a, s, layer):
        before = s.angle
        s.angle = self.angle(a, s.angle) % codec.COUNTS_PER_REV
        layer.record(a, self.name, value=s.angle - before,
                     detail=f"encoder {s.joint + 1}: {before} -> {s.angle} counts")


@register
class Bias(AngleKind):
    name, doc = "bias", "the angle is off by `counts` (or `rad`, rounded)"
    params = {"counts": (None, number_rule(-2048, 2048, integer=True)), "rad": (None, number_rule(-math.pi, math.pi))}
    need_one = exclusive = ("counts", "rad")

    def angle(self, a, angle):
        c = a.spec.param("counts")
        return angle + (round(a.spec.param("rad") / codec.COUNT) if c is None else c)


@register
class Noise(AngleKind):
    name, doc = "noise", "Gaussian noise of `std` rad on the reading (rounded to counts)"
    params = {"std": (None, number_rule(0.0, 1.0, lo_open=True))}
    need_one = ("std",)

    def angle(self, a, angle):
        return angle + round(a.rng.gauss(0.0, a.spec.param("std")) / codec.COUNT)


@register
class Resolution(AngleKind):
    name, doc = "resolution", "only the top `bits` of the 12 are kept"
    params = {"bits": (None, number_rule(1, 11, integer=True))}
    need_one = ("bits",)

    def angle(self, a, angle):
        drop = 12 - a.spec.param("bits")
        return angle >> drop << drop


# ---------------------------------------------------------------------------- the drives

class DriveKind(Kind):
    """What the motor really makes, what the drive reports, its fault state (PlantNode
    .drive_hook), at each SYNC: `act` when the fault fires."""
    layer, default_target, example_target = "drive", "drive", "drive2"

    def resolve(self, target):
        return units(target, "drive")

    def drive(self, a, layer, i, d, cmd):
        if not a.fires(layer.trial, layer.step):
            return cmd, False
        return self.act(a, layer, i, d, cmd)


_CODE = {"code": (codec.EMCY_INJECTED, number_rule(0x1000, 0xFFFF, integer=True))}
_REPORT = ("commanded", one_of_rule("commanded", "applied"))


@register
class Emcy(DriveKind):
    name, doc, params = "emcy", "the drive faults and sends EMCY `code`", _CODE
    emcy = True

    def act(self, a, layer, i, d, cmd):
        if d.sm.state == State.FAULT:
            return cmd, False
        code = a.spec.param("code")
        layer.node._fault(i, code, "injected", emcy=self.emcy)
        layer.record(a, self.name, value=code, detail=f"drive {i + 1}: Fault, code 0x{code:04X}"
                     + ("" if self.emcy else " (no EMCY)"))
        return 0, True


@register
class FaultBit(Emcy):
    name = "fault_bit"
    doc = "the drive faults (statusword Fault bit, zero torque) without sending an EMCY"
    emcy = False


@register
class Saturation(DriveKind):
    name = "saturation"
    doc = "the torque saturates at `limit` N m; `flag`: the drive sets the internal-limit bit"
    params = {"limit": (None, number_rule(0.0, 1.0)), "flag": (True, bool_rule)}
    need_one = ("limit",)

    def act(self, a, layer, i, d, cmd):
        lim = int(round(a.spec.param("limit") / codec.TORQUE_UNIT))
        if -lim <= cmd <= lim:
            return cmd, False
        new = lim if cmd > lim else -lim
        if a.spec.param("flag"):
            d.sm.internal_limit = True
        d.applied = new
        layer.record(a, "saturated", value=new * codec.TORQUE_UNIT,
                     detail=f"drive {i + 1}: {cmd} -> {new} per mille")
        return new, False


@register
class Gain(DriveKind):
    name, doc = "gain", "the motor makes `gain` x the command; `report`: what torque actual shows"
    params = {"gain": (None, number_rule(0.0, 10.0)), "report": _REPORT}
    need_one = ("gain",)

    def act(self, a, layer, i, d, cmd):
        new = int(round(cmd * a.spec.param("gain")))
        if a.spec.param("report") == "applied":
            d.applied = new
        layer.record(a, "gain", value=new * codec.TORQUE_UNIT, detail=f"drive {i + 1}: {cmd} -> {new} per mille")
        return new, False


@register
class DeadTime(DriveKind):
    name, doc = "dead_time", "the command acts `periods` SYNCs late; `report`: what torque actual shows"
    params = {"periods": (1, number_rule(1, 100, integer=True)), "report": _REPORT}

    def drive(self, a, layer, i, d, cmd):
        dead = layer.dead_line(i)          # the delay line runs whether or not it fires
        dead.append(cmd)
        late = dead.popleft() if len(dead) > a.spec.param("periods") else 0
        if not a.fires(layer.trial, layer.step):
            return cmd, False
        if a.spec.param("report") == "applied":
            d.applied = late
        layer.record(a, "dead_time", value=late * codec.TORQUE_UNIT,
                     detail=f"drive {i + 1}: {late} per mille applied, {cmd} commanded")
        return late, False


@register
class Rogue(DriveKind):
    name, doc = "rogue", "the drive applies and reports `torque` N m whatever it was sent (no saturation)"
    params = {"torque": (None, number_rule(-1.0, 1.0))}
    need_one = ("torque",)

    def act(self, a, layer, i, d, cmd):
        new = int(round(a.spec.param("torque") / codec.TORQUE_UNIT))
        d.applied = new
        layer.record(a, "rogue", value=new * codec.TORQUE_UNIT,
                     detail=f"drive {i + 1}: {new} per mille, commanded {cmd}")
        return new, False


# ---------------------------------------------------------------------------- the plant

class PlantKind(Kind):
    layer, default_target = "plant", "plant"

    def resolve(self, target):
        return fixed(target, "plant")


@register
class Param(PlantKind):
    name = "param"
    doc = "FMU parameter `name` scaled by `scale` (or set to `value`) from the trial's reset on"
    params = {"name": (None, _param_name), "scale": (None, number_rule(0.0, 100.0, lo_open=True)),
              "value": (None, number_rule())}
    need_one = exclusive = ("scale", "value")

    def check(self, params, where):
        params = super().check(params, where)
        if "name" not in params:
            raise UserError(f"{where}: needs name (the arm parameter)")
        return params

    def at_reset(self, a, layer, params, true):
        """true: the true plant's parameter table (plants.params.TRUE)."""
        if not a.open(layer.trial) or not a.fires(layer.trial, a.s_lo):
            return
        f = a.spec
        name = f.param("name")
        base = params.get(name, true.as_dict()[name])
        v = base * f.param("scale") if f.param("scale") is not None else f.param("value")
        try:
            true.with_values(**{**params, name: v})
        except ValueError as exc:
            raise UserError(f"faults[{f.index}] (param): {exc}") from None
        params[name] = v
        layer.record(a, "param", value=v, detail=f"{name} = {v:g} (was {base:g})", step=0)


@register
class Kill(PlantKind):
    name = "kill"
    doc = "the plant dies at the SYNC: its thread stops (in-process) or its process is SIGKILLed"
    layer = "plant"

    def incoming(self, a, port, fid, data, sync, trial, step):
        if sync and a.fires(trial, step):
            port.layer.kill(a)
            return True
        return False


# ---------------------------------------------------------------------------- the host

@register
class Overrun(Kind):
    name, layer, default_target = "overrun", "host", "controller"
    doc = "the policy call takes `ms` longer (a sleep around it)"
    params = {"ms": (None, number_rule(0.0, 60_000.0, lo_open=True))}
    need_one = ("ms",)

    def resolve(self, target):
        return fixed(target, "controller")

    def policy(self, a, records, trial, j):
        if not a.fires(trial, j):
            return
        ms = a.spec.param("ms")
        records.append({"t_ns": time.time_ns(), "trial": trial, "step": int(j),
                        "fault": a.spec.index, "kind": "overrun", "target": a.spec.target,
                        "action": "overrun", "id": -1, "data": [], "value": ms * 1e-3,
                        "detail": f"policy call {ms:g} ms longer", "spec": a.spec.compact()})
        time.sleep(ms * 1e-3)
