"""The network FMU at run time, as an LS-BUS importer drives it (Event Mode, clocks).

    fmu = BusFMU(path=None, params={...}, x0=..., settings={"period": 1e-3, ...})
    tx = fmu.boot                     # Tx_Data of the initial Event Mode (boot-up messages)
    tx = fmu.step_to(t)               # doStep to t; Tx_Data if the step asked for Event Mode
    tx = fmu.event(rx)                # Event Mode at the current time: Rx_Data in, Tx_Data out
    x, tau = fmu.truth()              # after the last SYNC: state (6,), applied torque (3,)
    k, counter = fmu.sync_info()
    fmu.next_event                    # FMU time of the next timer (heartbeat, watchdog), or inf

`step_to` and `event` are the hot path: the FMI C functions called through ctypes with
preallocated arguments (as fmus/runtime.py ArmFMU does), keeping the interpreter lock.
Anything the FMU refuses is a one-line UserError quoting its log message.
"""
from __future__ import annotations

import collections
import ctypes
import io
import math
import shutil
import tempfile
import zipfile
from pathlib import Path

from can_bridge.device import bus_fmu as spec
from fmus.fmu_file import library_problem
from plants.errors import UserError
from plants.params import PARAMETER_NAMES

_STATUS = ("OK", "WARNING", "DISCARD", "ERROR", "FATAL")


class BusFMU:
    def __init__(self, path: str | Path | None = None, *, params: dict | None = None, x0=None,
                 settings: dict | None = None, can_fault: int = 0) -> None:
        from fmpy.fmi3 import FMU3Slave

        self.slave = None
        self._tmpdir = None
        self.log: collections.deque = collections.deque(maxlen=50)
        self.path = Path(path) if path else spec.ensure_bus_fmu()
        fmu = spec.checked(self.path)
        md = fmu.md
        self.variables = {v.name: v for v in md.modelVariables}
        self._tmpdir = tempfile.mkdtemp(prefix="hil-arm-bus-")
        try:
            with zipfile.ZipFile(io.BytesIO(fmu.data)) as zf:   # the bytes that were checked
                zf.extractall(self._tmpdir)
            # a library that would kill this process in dlopen (SIGBUS) is refused first
            problem = library_problem(fmu, Path(self._tmpdir, *fmu.binary.split("/")))
            if problem:
                raise UserError(f"{self.path}: refusing to load {fmu.binary}: {problem}")
            self.slave = FMU3Slave(guid=md.guid, unzipDirectory=self._tmpdir,
                                   modelIdentifier=spec.MODEL_IDENTIFIER, instanceName="arm_bus")
            self.slave.instantiate(eventModeUsed=True, logMessage=self._on_log_cb())
        except UserError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            raise UserError(f"cannot load bus FMU {self.path}: {self._last() or exc}") from None
        try:
            self._hot_path()
            self._initialize(params or {}, x0, settings or {}, can_fault)
        except BaseException:
            self.close()
            raise

    # ---- set-up ----------------------------------------------------------------------------
    def _on_log_cb(self):
        def on_log(env, status, category, message):
            try:   # called from C: never raise
                self.log.append((int(status), message.decode("utf-8", "replace") if message else ""))
            except Exception:
                pass
        return on_log

    def _last(self) -> str:
        return self.log[-1][1] if self.log else ""

    def _check(self, what: str, status: int) -> None:
        if status:
            msg = self._last() or f"status {_STATUS[status] if 0 <= status < 5 else status}"
            raise UserError(f"bus FMU: {what} refused: {msg}")

    def _set(self, name: str, value) -> None:
        from fmpy.fmi1 import FMICallException

        v = self.variables.get(name)
        if v is None or v.causality not in ("parameter", "input"):
            raise UserError(f"bus FMU: no parameter {name!r}")
        setter = {"Float64": self.slave.setFloat64, "Int32": self.slave.setInt32,
                  "Boolean": self.slave.setBoolean}[v.type]
        try:
            setter([v.valueReference], [value])
        except FMICallException:
            self._check(f"{name} = {value!r}", 3)

    def _initialize(self, params: dict, x0, settings: dict, can_fault: int) -> None:
        from fmpy.fmi1 import FMICallException

        for name, value in params.items():
            if name not in PARAMETER_NAMES:
                raise UserError(f"unknown FMU parameter {name!r}; known: " + ", ".join(PARAMETER_NAMES))
            self._set(name, float(value))
        if x0 is not None:
            for name, value in zip(spec.fb.START_NAMES, [float(v) for v in x0]):
                self._set(name, value)
        for name, value in settings.items():
            self._set(name, value)
        if can_fault:
            self._set("can_fault", int(can_fault))
        try:
            self.slave.enterInitializationMode(startTime=0.0)
            self.slave.exitInitializationMode()       # now in Event Mode (eventModeUsed)
        except FMICallException as exc:
            self._check("initialization", exc.status)
        self.time = 0.0
        self.boot = self._update_and_read()
        self._check("fmi3EnterStepMode", self._c_step_mode(self._inst))

    def _hot_path(self) -> None:
        from fmpy.fmi3 import fmi3Binary, fmi3Boolean, fmi3Clock, fmi3Float64, fmi3Int32, fmi3ValueReference

        dll = self.slave.dll
        proto = ctypes.PYFUNCTYPE(ctypes.c_int)
        (self._c_do, self._c_event, self._c_step_mode, self._c_update, self._c_set_bin,
         self._c_get_bin, self._c_set_clock, self._c_get_f64, self._c_get_i32, self._c_set_i32) = (
            proto((n, dll)) for n in ("fmi3DoStep", "fmi3EnterEventMode", "fmi3EnterStepMode",
                                      "fmi3UpdateDiscreteStates", "fmi3SetBinary", "fmi3GetBinary",
                                      "fmi3SetClock", "fmi3GetFloat64", "fmi3GetInt32", "fmi3SetInt32"))
        self._inst = ctypes.c_void_p(self.slave.component)
        self._one = ctypes.c_size_t(1)
        self._c_t, self._c_dt = ctypes.c_double(0.0), ctypes.c_double(0.0)
        self._c_true = fmi3Boolean(True)
        self._flags = [fmi3Boolean() for _ in range(5)]
        self._next = fmi3Float64()
        self._refs = tuple(ctypes.byref(b) for b in self._flags)
        self._last_time = fmi3Float64()
        self._vr_rx = (fmi3ValueReference * 1)(spec.VR_RX_DATA)
        self._vr_tx = (fmi3ValueReference * 1)(spec.VR_TX_DATA)
        self._vr_rx_clock = (fmi3ValueReference * 1)(spec.VR_RX_CLOCK)
        self._active = (fmi3Clock * 1)(True)
        self._size = (ctypes.c_size_t * 1)()
        self._bin = (fmi3Binary * 1)()
        self._vr_truth = (fmi3ValueReference * 9)(*range(spec.VR_X, spec.VR_X + 6), *range(spec.VR_TAU, spec.VR_TAU + 3))
        self._truth = (fmi3Float64 * 9)()
        self._n9 = ctypes.c_size_t(9)
        self._vr_sync = (fmi3ValueReference * 2)(spec.VR_SYNC_K, spec.VR_SYNC_COUNTER)
        self._sync = (fmi3Int32 * 2)()
        self._n2 = ctypes.c_size_t(2)
        self._vr_fault = (fmi3ValueReference * 1)(spec.VR_CAN_FAULT)
        self._fault = (fmi3Int32 * 1)()
        self._u8p = ctypes.POINTER(ctypes.c_uint8)
        self.next_event = math.inf

    # ---- the hot path ------------------------------------------------------------------------
    def _update_and_read(self) -> bytes:
        """In Event Mode: fmi3UpdateDiscreteStates, then Tx_Data (b"" if none)."""
        r = self._refs
        self._check("fmi3UpdateDiscreteStates",
                    self._c_update(self._inst, r[0], r[1], r[2], r[3], r[4], ctypes.byref(self._next)))
        self.next_event = self._next.value if self._flags[4].value else math.inf
        self._check("fmi3GetBinary", self._c_get_bin(self._inst, self._vr_tx, self._one, self._size,
                                                     self._bin, self._one))
        n = self._size[0]
        return ctypes.string_at(self._bin[0], n) if n else b""

    def event(self, rx: bytes, inputs: dict | None = None, params: dict | None = None) -> bytes:
        """Event Mode at the current time: the Int32 `inputs` {value reference: value} and the
        arm's tunable `params` {name: value} (from the next bench reset on) set, the
        operations `rx` in (Rx_Clock), Tx_Data out."""
        inst = self._inst
        self._check("fmi3EnterEventMode", self._c_event(inst))
        if inputs:
            self.set_ints(inputs)
        if params:
            try:
                self.set_params(params)
            except UserError:   # refused as a whole: back to Step Mode, nothing taken
                self._c_step_mode(inst)
                raise
        if rx:
            self._size[0] = len(rx)
            self._bin[0] = ctypes.cast(ctypes.c_char_p(rx), self._u8p)
            self._check("fmi3SetBinary", self._c_set_bin(inst, self._vr_rx, self._one, self._size,
                                                         self._bin, self._one))
            self._check("fmi3SetClock", self._c_set_clock(inst, self._vr_rx_clock, self._one, self._active))
        tx = self._update_and_read()
        self._check("fmi3EnterStepMode", self._c_step_mode(inst))
        return tx

    def step_to(self, t: float) -> bytes:
        """doStep from the FMU's time to t (nothing if t is not later); then, if the FMU asked
        for it, an Event Mode without input: the operations its timers produced."""
        dt = t - self.time
        if not dt > 0:
            return b""
        self._c_t.value, self._c_dt.value = self.time, dt
        r = self._refs
        self._check("fmi3DoStep", self._c_do(self._inst, self._c_t, self._c_dt, self._c_true, r[0], r[1], r[2],
                                              ctypes.byref(self._last_time)))
        self.time = self.time + dt
        return self.event(b"") if self._flags[0].value else b""

    def truth(self) -> tuple[list, tuple]:
        self._check("fmi3GetFloat64", self._c_get_f64(self._inst, self._vr_truth, self._n9, self._truth, self._n9))
        v = self._truth[:]
        return v[:6], (v[6], v[7], v[8])

    def sync_info(self) -> tuple[int, int]:
        self._check("fmi3GetInt32", self._c_get_i32(self._inst, self._vr_sync, self._n2, self._sync, self._n2))
        return self._sync[0], self._sync[1]

    def set_can_fault(self, level: int) -> None:
        """0 none, 1 error passive, 2 bus-off: reported by the FMU's next operations."""
        self._fault[0] = int(level)
        self._check("can_fault", self._c_set_i32(self._inst, self._vr_fault, self._one, self._fault, self._one))

    def set_ints(self, inputs: dict) -> None:
        """Int32 inputs {value reference: value} (the fault injection inputs)."""
        from fmpy.fmi3 import fmi3Int32, fmi3ValueReference

        n = len(inputs)
        vrs, vals = (fmi3ValueReference * n)(*inputs), (fmi3Int32 * n)(*inputs.values())
        self._check("fmi3SetInt32", self._c_set_i32(self._inst, vrs, ctypes.c_size_t(n), vals, ctypes.c_size_t(n)))

    def set_params(self, params: dict) -> None:
        """The arm's parameters {name: value}, all in one call (the FMU checks them as a whole)."""
        from fmpy.fmi1 import FMICallException

        unknown = sorted(set(params) - set(PARAMETER_NAMES))
        if unknown:
            raise UserError(f"unknown FMU parameter {unknown[0]!r}; known: " + ", ".join(PARAMETER_NAMES))
        try:
            self.slave.setFloat64([self.variables[n].valueReference for n in params],
                                  [float(v) for v in params.values()])
        except FMICallException:
            self._check("arm parameters " + ", ".join(params), 3)

    def get_param(self, name: str) -> float:
        return self.slave.getFloat64([self.variables[name].valueReference])[0]

    def get_int(self, name: str) -> int:
        from fmpy.fmi3 import fmi3Int32, fmi3ValueReference

        vr = (fmi3ValueReference * 1)(self.variables[name].valueReference)
        out = (fmi3Int32 * 1)()
        self._check("fmi3GetInt32", self._c_get_i32(self._inst, vr, self._one, out, self._one))
        return out[0]

    def close(self) -> None:
        s, self.slave = self.slave, None
        if s is not None:
            try:
                s.terminate()
            except Exception:
                pass
            try:
                s.freeInstance()
            except Exception:
                pass
        if self._tmpdir:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None
