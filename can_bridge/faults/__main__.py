"""`python -m can_bridge.faults`: every fault kind, its layer, default target and parameters."""

from can_bridge.faults import describe

print(describe())
