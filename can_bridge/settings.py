"""The wire's choices as enums, shared by the configuration, the command line and the nodes;
and the settings of a rig: how the controller talks to the arm, and the stand-in hardware."""
from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from plants.fields import Settings, SettingError, choice, flag, number, table, text
from plants.params import check_arm_overrides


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
    measure_timeout: float = number(1.0, positive=True)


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
