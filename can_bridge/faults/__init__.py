"""Faults as configuration: what to break, where, when; injected at the wire or inside the
stand-in hardware, never in the controller.

The package: `spec` (targets, windows, FaultSpec, parse_fault: a spec is parsed once and
passed on as an object), `kinds` (every kind is one object with its rules and its own
hooks: a new kind is one entry there), `layer` (the plant side: FaultLayer, the encoder and
drive hooks, the FMU parameters), `port` (the wire: FaultyPort), `host` (the rig's side:
the records, the host faults around the policy).

A fault is a kind, a target, a window and parameters. In the session TOML, one table per
fault (a top-level array of tables), or `hil run --fault SPEC` with the compact form
`kind:target,key=value,...`:

    [[faults]]
    kind = "drop"            # what happens (faults.kinds)
    target = "rpdo1"         # which frames / encoder / drive (see "Targets")
    trials = "1-"            # window: trials (int, "a-b", "a-" or [a, b]) ...
    steps = "50-99"          # ... and SYNC steps j of the trial, or time = "0.05-0.1" (s)
    every = 10               # selector: every k-th match, p = probability, count = at most n
                             # per trial, seed (of p and of random parameters)

    --fault drop:rpdo1,trials=1-,steps=50-99,every=10

Where each kind acts (layers):

    wire     a `FaultyPort` around the plant node's hot-path port: the plant's side is the
             "hardware" side, so these are faults of the wire or of the device. SYNC and
             RPDO1 are faulted on their way into the plant, encoder, TPDO1 and bench truth
             frames on their way out. Service frames (SDO, NMT, EMCY, heartbeats) pass.
    encoder  `Encoders.hook`: the AS5045 reading before it is framed.
    drive    `PlantNode.drive_hook`: the torque the motor really makes, what the drive
             reports, its fault state.
    plant    FMU parameter changes at the reset that starts a trial (ArmFMU.params); a
             process kill (the plant thread stopped in-process, SIGKILL of a `hil plant`
             child).
    host     the controller's host: `RigFaults.wrap_policy` delays the policy call (the
             session wraps each trial's policy; the controller's code is not touched).

Steps: j = 0..N counts the SYNCs of a trial as they reach the fault layer (the controller's
j); a setpoint that answers SYNC j, and the plant's answer to it, are in step j. Trials
count the plant's bench resets (`first_trial` on resume). Nothing is injected before the
first reset (connection set-up).

`FaultLayer(specs, period).install(node)` puts the layer around a PlantNode (nothing is
installed for an empty list: no cost on the hot path); `PlantProcess.faults` carries the
specs to a plant child process as JSON. Every injection is a record (time, trial, step,
fault index, kind, target, action, CAN id, data, value, detail) that the session logs on
/fault/injected: `RigFaults.take()` after each trial (in-process from a queue, from a
child through a JSON-lines file).
"""
from __future__ import annotations

from can_bridge.faults.spec import (KINDS, FaultSpec, Kind, check_rig, describe, frame_ids,
                                    parse_fault, parse_faults)
from can_bridge.faults import kinds as _kinds  # noqa: F401 - its classes fill KINDS
from can_bridge.faults.layer import Active, FaultLayer, Recorder
from can_bridge.faults.port import FaultyPort
from can_bridge.faults.host import RigFaults, rig_faults

__all__ = ["KINDS", "Active", "FaultLayer", "FaultSpec", "FaultyPort", "Kind", "Recorder",
           "RigFaults", "check_rig", "describe", "frame_ids", "parse_fault", "parse_faults",
           "rig_faults"]
