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
    FIFO = "fifo"


class SyncSource(StrEnum):
    """Who produces SYNC in real time: the kernel's broadcast manager where the bus has one
    (auto: SocketCAN) or must (kernel), or the controller's own loop (any interface)."""
    AUTO = "auto"
    KERNEL = "kernel"
    LOOP = "loop"


class RxPath(StrEnum):
    """The controller's hot receive with the kernel's SYNC: in the loop, or a thread of its own."""
    INLINE = "inline"
    THREAD = "thread"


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
    # real time: the SYNC producer and the controller's receive path
    sync: SyncSource = choice(SyncSource.AUTO)
    sync_trim: float = number(0.0, nonneg=True)    # s off the kernel's SYNC interval (its timer re-arms late)
    rx: RxPath = choice(RxPath.INLINE)
    sched: Scheduling = choice(Scheduling.DEFAULT)  # the loop's thread during a run, the stand-in's process
    rcvbuf: int = number(1 << 20, positive=True, integer=True)   # bytes: the controller's hot sockets
    spin: float = number(2e-4, nonneg=True)        # s the loop's own SYNC producer spins before a
                                                   # SYNC; with the kernel's: > 0 polls for it
    max_missed: int = number(20, positive=True, integer=True)    # consecutive misses that abort a run
    # the controller's other timeouts
    sdo_timeout: float = number(0.5, positive=True)        # s for one SDO answer
    connect_timeout: float = number(0.0, nonneg=True)      # s for the nodes; 0: 30 for a plant we start, else 5
    enable_timeout: float = number(1.0, positive=True)     # s per CiA 402 transition (statusword polled)
    # the drives' watchdogs (the stand-in's; on the robot, what its drives are set to)
    rpdo_timeout: int = number(10, positive=True, integer=True)      # SYNCs without a setpoint -> Fault
    sync_loss_cycles: int = number(8, positive=True, integer=True)   # cycles 0x1006 without SYNC -> Fault
    sync_timeout: float = number(1.0, positive=True)       # s without SYNC -> Fault when 0x1006 = 0 (lockstep)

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
