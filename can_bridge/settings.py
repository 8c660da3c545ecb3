"""The wire's choices as enums, shared by the configuration, the command line and the nodes;
and the settings of a rig: how the controller talks to the arm, and the stand-in hardware."""
from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from plants.fields import Settings, SettingError, choice, flag, number, table, text
from plants.params import TRUE, check_arm_overrides


class Timing(StrEnum):
    """Who paces SYNC: the loop as fast as answers come (lockstep) or the wall clock."""
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class Sensing(StrEnum):
    """Where the controller's state comes from: 12-bit encoders, or the bench's exact state."""
    ENCODERS = "encoders"
    IDEAL = "ideal"


class SetpointTiming(StrEnum):
    """When a setpoint acts: the period right after the SYNC it answers, or one later (CST)."""
    IDEAL = "ideal"
    DELAYED = "delayed"


class EstimatorName(StrEnum):
    """Velocity estimators of can_bridge.estimator."""
    ALPHA_BETA = "alpha-beta"
    LOWPASS = "lowpass"
    DIFF = "diff"


class Scheduling(StrEnum):
    """Process scheduling policy (can_bridge.ports.set_scheduling)."""
    DEFAULT = "default"
    BATCH = "batch"


# ---- the [wire] and [plant] sections: what a rig is made of -------------------------------


@dataclass(frozen=True)
class WireSettings(Settings):
    """How the controller talks to the arm (the [wire] section)."""

    bus: str = text("virtual", nonempty="a bus spec such as virtual or socketcan:vcan0")
    timing: Timing = choice(Timing.LOCKSTEP)
    setpoint_timing: SetpointTiming = choice(SetpointTiming.IDEAL)
    sensing: Sensing = choice(Sensing.ENCODERS)
    estimator: EstimatorName = choice(EstimatorName.ALPHA_BETA)
    bandwidth: float = number(40.0, positive=True)
    start_plant: bool = flag(True)
    measure_timeout: float = number(0.1, positive=True)    # s per step, for the step's own frames
    heartbeat_ms: int = number(10, positive=True, integer=True)          # the master's heartbeat
    heartbeat_timeout_ms: int = number(100, positive=True, integer=True)  # the drives consume it
    torque_tolerance: int = number(1, nonneg=True, integer=True)  # per mille, torque actual check
    max_missed_fraction: float = number(0.01, lo=0.0, hi=1.0)  # real time: share of N a trial may miss

    def check(self) -> None:
        if not self.heartbeat_ms < self.heartbeat_timeout_ms <= 0xFFFF:
            raise SettingError("heartbeat_timeout_ms", f"expected more than heartbeat_ms = "
                               f"{self.heartbeat_ms} and at most 65535, got {self.heartbeat_timeout_ms}")


@dataclass(frozen=True)
class PlantSettings(Settings):
    """The stand-in hardware (the [plant] section): FMU, parameter overrides, encoder noise."""

    fmu: str = text("")
    params: dict = table(check_arm_overrides)
    encoder_noise: float = number(0.0, nonneg=True)
    seed: int = number(0, nonneg=True, integer=True)

    def check(self) -> None:
        if self.fmu and not Path(self.fmu).is_file():
            raise SettingError("fmu", f"expected the path of an .fmu file, {self.fmu!r} does not exist")
        # the ranges of ArmParams, checked here rather than when the plant starts
        try:
            TRUE.with_values(**self.params)
        except ValueError as exc:
            raise SettingError("params", str(exc)) from None
