"""Time per SYNC of the stand-in, PlantNode (Python around the physics FMU) against FmuNode
(the network FMU through LS-BUS): the same burst (three RPDO1, SYNC) in lockstep on a
virtual bus, answered in the sender's thread, as in a session.

    hil bus-fmu bench [--syncs 5000]
"""
from __future__ import annotations

import os
import statistics
import time

from can_bridge.wire import bus as canbus
from can_bridge.wire import codec
from can_bridge.wire.ports import make_port

ANSWERS = codec.ENCODER_IDS + codec.DRIVE_TPDO_IDS


def _node(kind: str, bus: str):
    if kind == "fmu":
        from can_bridge.device.fmu_node import FmuNode
        return FmuNode(bus).start(in_sender=True)
    from can_bridge.device.plant_node import PlantNode
    return PlantNode(bus).start(in_sender=True)


def time_per_sync(kind: str, syncs: int = 5000, rounds: int = 5) -> dict:
    """Median over `rounds` of the mean time [us] per lockstep burst, and the frames answered."""
    bus = f"virtual:bench-bus-{os.getpid()}-{kind}"
    node = _node(kind, bus)
    peer = canbus.open_bus(bus, ANSWERS)
    try:
        port = make_port(peer)
        port.send(codec.NMT_ID, bytes([codec.NMT_START, 0]))
        time.sleep(0.3)           # PlantNode: NMT goes through canopen's notifier thread
        port.drain()
        rpdo = [(i, codec.encode_rpdo(0x0F, 0)) for i in codec.DRIVE_RPDO_IDS]
        means, answered, counter = [], 0, 0
        for r in range(rounds + 1):
            t = time.perf_counter()
            for _ in range(syncs):
                counter = counter % codec.SYNC_COUNTER_MAX + 1
                port.send_many(rpdo)
                port.send(codec.SYNC_ID, bytes([counter]))
            dt = time.perf_counter() - t
            answered = port.drain()
            if r:                 # the first round warms up
                means.append(dt / syncs * 1e6)
        return {"device": kind, "us_per_sync": statistics.median(means), "rounds": means,
                "answers_per_sync": answered / syncs}
    finally:
        peer.shutdown()
        node.close()


def main(syncs: int = 5000) -> int:
    us = {}
    for kind in ("python", "fmu"):
        r = time_per_sync(kind, syncs)
        us[kind] = r["us_per_sync"]
        print(f"{kind:>6}: {r['us_per_sync']:7.1f} us per SYNC (median of {len(r['rounds'])} rounds of "
              f"{syncs}; {r['answers_per_sync']:.0f} frames answered per SYNC)")
    # absolute times move 2x between these machines: the ratio measured in one run holds
    print(f" ratio: fmu / python {us['fmu'] / us['python']:.2f}")
    return 0
