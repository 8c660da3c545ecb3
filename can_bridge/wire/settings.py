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


class TimingSetting(StrEnum):
    """[wire] timing: auto is real time for a device the harness did not start (a robot
    moves in continuous time) and lockstep for its own stand-in (deterministic, fast)."""
    AUTO = "auto"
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
    """Velocity estimators of can_bridge.master.estimator."""
    ALPHA_BETA = "alpha-beta"
    LOWPASS = "lowpass"
    DIFF = "diff"


class Scheduling(StrEnum):
    """Process scheduling policy (can_bridge.host.set_scheduling)."""
    DEFAULT = "default"
    BATCH = "batch"
    FIFO = "fifo"
    AUTO = "auto"       # SCHED_FIFO where permitted, else the default (a stand-in plant)


class SyncSource(StrEnum):
    """Who produces SYNC in real time: the kernel's broadcast manager where the bus has one
    (auto: SocketCAN) or must (kernel), or the controller's own loop (any interface)."""
    AUTO = "auto"
    KERNEL = "kernel"
    LOOP = "loop"


class AnswerOrder(StrEnum):
    """The order in which the stand-in's devices answer a SYNC on the wire: by CAN id, as
    on a real bus where they lose arbitration to lower ids (the drives' TPDOs first), the
    encoders first, or interleaved. The controller accepts any."""
    ARBITRATION = "arbitration"
    ENCODERS_FIRST = "encoders-first"
    INTERLEAVED = "interleaved"


class PlantDevice(StrEnum):
    """What stands in for the arm's devices: PlantNode in Python around the physics FMU, or
    the network FMU (FMI-LS-BUS; drives, encoders and physics in C, can_bridge.device.fmu)."""
    PYTHON = "python"
    FMU = "fmu"


class RxPath(StrEnum):
    """The controller's hot receive: in the loop's thread (a receiver thread of its own was
    measured slower in the UML guest, and the kernel's SYNC now reads one wire-ordered
    stream that a second reader would split)."""
    INLINE = "inline"


# ---- the [wire] and [plant] sections: what a rig is made of -------------------------------


@dataclass(frozen=True)
class WireSettings(Settings):
    """How the controller talks to the arm (the [wire] section)."""

    bus: str = text("virtual", nonempty="a bus spec such as virtual or socketcan:vcan0")   # INTERFACE:CHANNEL[,k=v] (python-can), or virtual
    timing: TimingSetting = choice(TimingSetting.AUTO)   # lockstep: SYNC when the plant has answered; realtime: on the clock; auto: lockstep with our plant
    setpoint_timing: SetpointTiming = choice(SetpointTiming.IDEAL)   # when a setpoint acts: the period right after its SYNC (ideal) or one later (delayed, CST)
    sensing: Sensing = choice(Sensing.ENCODERS)      # what the controller measures: 12-bit encoder counts, or the exact state
    estimator: EstimatorName = choice(EstimatorName.ALPHA_BETA)   # the joint velocity from the counts
    bandwidth: float = number(40.0, positive=True)   # Hz, the estimator's bandwidth
    start_plant: bool = flag(True)                   # start the stand-in plant (false: --no-plant, talk to what answers)
    measure_timeout: float = number(0.1, positive=True)    # s per step, for the step's own frames
    heartbeat_ms: int = number(10, positive=True, integer=True)          # the master's heartbeat
    heartbeat_timeout_ms: int = number(100, positive=True, integer=True)  # the drives consume it
    torque_tolerance: int = number(1, nonneg=True, integer=True)  # per mille, torque actual check
    max_missed_fraction: float = number(0.01, lo=0.0, hi=1.0)  # real time: share of N a trial may miss
    # real time: the SYNC producer and the controller's receive path
    sync: SyncSource = choice(SyncSource.AUTO)
    sync_trim: float = number(0.0, nonneg=True)    # s off the kernel's SYNC interval (its timer re-arms late)
    rx: RxPath = choice(RxPath.INLINE)               # how the loop receives its frames (inline: in the loop's own thread)
    sched: Scheduling = choice(Scheduling.DEFAULT)  # the loop's thread during a run ([plant] sched: the stand-in's)
    rcvbuf: int = number(1 << 20, positive=True, integer=True)   # bytes: the controller's hot sockets
    spin: float = number(2e-4, nonneg=True)        # s the loop's own SYNC producer spins before a
                                                   # SYNC; with the kernel's: > 0 polls for it
    busy_wait: bool = flag(True)       # real time: poll, never sleep (an idle CPU wakes late)
    answer_reserve: float = number(2.5e-4, nonneg=True)   # s before the deadline kept for the
                                                   # policy and the send: missing frames are not
                                                   # waited for beyond it (real time)
    max_missed: int = number(20, positive=True, integer=True)    # consecutive misses that abort a run
    # the controller's other timeouts
    sdo_timeout: float = number(0.5, positive=True)        # s for one SDO answer
    connect_timeout: float = number(0.0, nonneg=True)      # s for the nodes; 0: 30 for a plant we start, else 5
    enable_timeout: float = number(1.0, positive=True)     # s per CiA 402 transition (statusword polled)
    # the drives' watchdogs (the stand-in's; on the robot, what its drives are set to)
    rpdo_timeout: int = number(10, positive=True, integer=True)      # SYNCs without a setpoint -> Fault
    sync_loss_cycles: int = number(8, positive=True, integer=True)   # cycles 0x1006 without SYNC -> Fault
    sync_timeout: float = number(1.0, positive=True)       # s without SYNC -> Fault when 0x1006 = 0 (lockstep)

    @property
    def effective_timing(self) -> Timing:
        """The timing a run uses: `timing`, with auto resolved (see TimingSetting)."""
        if self.timing == TimingSetting.AUTO:
            return Timing.LOCKSTEP if self.start_plant else Timing.REALTIME
        return Timing(self.timing.value)

    def warning(self) -> str:
        """A one-line warning for a combination that works but is rarely what is meant."""
        if self.timing == TimingSetting.LOCKSTEP and not self.start_plant:
            return ("timing = lockstep with a device the harness did not start (--no-plant): "
                    "SYNC then comes as fast as the loop runs, not at the control period; "
                    "right only for a simulator that steps on SYNC (a robot needs realtime)")
        return ""

    def check(self) -> None:
        if not self.heartbeat_ms < self.heartbeat_timeout_ms <= 0xFFFF:
            raise SettingError("heartbeat_timeout_ms", f"expected more than heartbeat_ms = "
                               f"{self.heartbeat_ms} and at most 65535, got {self.heartbeat_timeout_ms}")


@dataclass(frozen=True)
class PlantSettings(Settings):
    """The stand-in hardware (the [plant] section): FMU, parameter overrides, encoder noise."""

    device: PlantDevice = choice(PlantDevice.PYTHON)   # python: PlantNode; fmu: the LS-BUS network FMU
    fmu: str = text("")                              # the plant FMU's path ("": the bundled one, built on first use)
    bus_fmu: str = text("")                          # device = fmu: the network FMU's path ("": the bundled arm_bus.fmu, built on first use)
    params: dict = table(check_arm_overrides)        # the true arm's parameter overrides of TRUE, NAME = value (SI)
    encoder_noise: float = number(0.0, nonneg=True)   # rad, std of white angle noise on each encoder reading (before the 12-bit rounding)
    seed: int = number(0, nonneg=True, integer=True)  # of the encoder noise and the start error
    start_error: float = number(0.0, nonneg=True)     # counts: a bench reset lands up to this far from q0 per
                                                      # joint (uniform, each reset), as homing leaves a robot
    start_velocity: float = number(0.0, nonneg=True)  # rad/s: and moving at up to this per joint
    reset: bool = flag(True)      # false: the bench refuses to reset the arm, as a robot
                                  # does (the controller homes it before every trial)
    answer_order: AnswerOrder = choice(AnswerOrder.ARBITRATION)   # of the answer to SYNC
    sched: Scheduling = choice(Scheduling.AUTO)   # its process (a child): auto = SCHED_FIFO
                                                  # where permitted, as a device answers at once

    def check(self) -> None:
        for name in ("fmu", "bus_fmu"):
            path = getattr(self, name)
            if path and not Path(path).is_file():
                raise SettingError(name, f"expected the path of an .fmu file, {path!r} does not exist")
        if self.device == PlantDevice.FMU and self.fmu:
            raise SettingError("fmu", "device = fmu runs the network FMU (bus_fmu), not the physics FMU")
        # the ranges of ArmParams, checked here rather than when the plant starts
        try:
            TRUE.with_values(**self.params)
        except ValueError as exc:
            raise SettingError("params", str(exc)) from None
