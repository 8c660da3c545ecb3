"""The arm FMU at run time: extract and instantiate once, reset between trials.

    from fmus.runtime import ArmFMU

    with ArmFMU(params={"tau_c1": 0.0}, step=1e-3) as arm:   # path None -> fmus.build.ensure_fmu()
        x = arm.reset()                 # (6,) = q1..q3, qd1..qd3 at time 0
        x = arm.step([0.05, 0.0, 0.0])  # hold tau (3,) over one doStep of arm.step_size
        y = arm.outputs()               # (9,) = q(3), qd(3), x_E, y_E, E_kin
        blob = arm.snapshot()           # serialized FMU state (bytes)
        arm.restore(blob)               # back to exactly that state (time, parameters included)

ArmFMU(path=None, params=None, step=1e-3, x0=None)
    path    a .fmu built by fmus.build; None builds/locates the project's one
    params  overrides of physical parameters by name (plants.params.PARAMETERS, or an
            ArmParams); applied at every reset, the rest keep the FMU defaults (= TRUE)
    step    communication step [s]: an integer multiple of the FMU's internal step (1e-4 s)
    x0      default start state (6,) for reset(); None -> the FMU's own (Q0, at rest)
Attributes: params (dict, the overrides), step_size, time (FMU time [s], read-only),
    x0, log (recent FMU log messages as (status, category, text)), slave (the FMPy
    FMU3Slave, for calls this class does not wrap).
Methods: reset(x0=None) -> x, step(tau) -> x, outputs() -> y, snapshot() -> bytes,
    restore(blob), close(); also a context manager.

Every bad input raises plants.errors.UserError with one line: a missing or unreadable
file, an FMU that is not this project's, an unknown parameter, a step that is not a
multiple of the internal step, a non-finite torque (refused here, before the FMU, which
refuses it too), and anything the FMU refuses (its log message is quoted).

The file checks are fmus/fmu_file.py.

The hot path (`step`) calls the FMI C functions directly with preallocated ctypes
arrays; `fmus/bench_fmu.py` compares it with FMPy's convenience wrappers.
"""
from __future__ import annotations

import collections
import ctypes
import io
import logging
import math
import shutil
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from fmus import build as _build
from fmus.fmu_file import _FMUFile, _one_line, _verify_library
from plants.errors import UserError
from plants.params import PARAMETER_NAMES, TRUE

_log = logging.getLogger(__name__)

# The harness's view of the value-reference layout; fmus/build.py is the one source.
INPUTS = tuple(_build.INPUT_NAMES)
OUTPUTS = tuple(o[0] for o in _build.OUTPUTS)
STATE = OUTPUTS[:6]
START = tuple(_build.START_NAMES)
_STATUS = ("OK", "WARNING", "DISCARD", "ERROR", "FATAL")


def check_step(step: float, internal: float) -> float:
    """`step` as a float if it is a positive integer multiple of `internal` (relative 1e-9)."""
    try:
        step = float(step)
    except (TypeError, ValueError):
        raise UserError(f"communication step must be a number, got {step!r}") from None
    n = round(step / internal) if math.isfinite(step) and step > 0 else 0
    if n < 1 or abs(n * internal - step) > 1e-9 * step:
        raise UserError(f"communication step {step!r} s is not an integer multiple of the FMU's "
                        f"internal step {internal!r} s")
    return step


class ArmFMU:
    """One instance of the arm FMU (see the module docstring)."""

    def __init__(self, path: str | Path | None = None, params: Mapping[str, float] | None = None,
                 step: float = 1e-3, x0=None):
        self.slave = None
        self._tmpdir: str | None = None
        self.log: collections.deque = collections.deque(maxlen=50)
        self._nlog = 0
        if path is None:
            path = _build.ensure_fmu()
        self.path = Path(path)
        fmu = _FMUFile(self.path)
        md = fmu.md
        self.model_description = md
        self._vr = {v.name: v.valueReference for v in md.modelVariables}
        self.internal_step = float(md.coSimulation.fixedInternalStepSize)
        self.params = self._check_params(params)
        self.step_size = check_step(step, self.internal_step)
        self.x0 = None if x0 is None else self._check_x0(x0)
        self._open(fmu)
        try:
            self.reset()
        except BaseException:
            self.close()
            raise

    # ---- setup ------------------------------------------------------------------------
    def _check_params(self, params) -> dict[str, float]:

        if params is None:
            return {}
        if hasattr(params, "as_dict"):
            params = params.as_dict()
        if not isinstance(params, Mapping):
            raise UserError(f"params must be a mapping of parameter names to values, got {type(params).__name__}")
        out: dict[str, float] = {}
        for name, value in params.items():
            if name not in PARAMETER_NAMES:
                hint = " (set the start state with x0)" if name in START else ""
                raise UserError(f"unknown FMU parameter {name!r}{hint}; known: " + ", ".join(PARAMETER_NAMES))
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise UserError(f"FMU parameter {name}: expected a number, got {value!r}") from None
            out[name] = value
        try:
            TRUE.with_values(**out)  # the same range checks as the controller's parameters
        except ValueError as exc:
            raise UserError(_one_line(exc)) from None
        return out

    @staticmethod
    def _check_x0(x0) -> np.ndarray:
        try:
            x = np.asarray(x0, dtype=float).reshape(6)
        except (TypeError, ValueError):
            raise UserError(f"start state x0 must be 6 numbers (q1..q3, qd1..qd3), got {x0!r}") from None
        if not np.all(np.isfinite(x)):
            raise UserError(f"start state x0 must be finite, got {x.tolist()}")
        return x

    def _open(self, fmu: _FMUFile) -> None:
        from fmpy.fmi3 import FMU3Slave, fmi3Boolean, fmi3Float64, fmi3ValueReference

        md = fmu.md
        self._tmpdir = tempfile.mkdtemp(prefix="hil-arm-fmu-")
        try:
            with zipfile.ZipFile(io.BytesIO(fmu.data)) as zf:  # the bytes that were checked
                zf.extractall(self._tmpdir)  # (zipfile drops absolute paths and "..")
        except Exception as exc:
            self.close()
            raise UserError(f"cannot extract FMU {self.path}: {_one_line(exc)}") from None
        library = Path(self._tmpdir, *fmu.binary.split("/"))
        # The ELF check in _FMUFile catches truncation; this catches the rest of what would kill
        # the process in dlopen: a child process loads it first (once per file version).
        problem = _verify_library(fmu.key, library)
        if problem:
            self.close()
            raise UserError(f"{self.path}: refusing to load {fmu.binary}: {problem}")
        try:
            self.slave = FMU3Slave(guid=md.guid, unzipDirectory=self._tmpdir, libraryPath=str(library),
                                   modelIdentifier=md.coSimulation.modelIdentifier, instanceName="arm")
        except Exception as exc:
            self.close()
            raise UserError(f"cannot load FMU {self.path}: {_one_line(exc)}") from None
        try:
            self.slave.instantiate(loggingOn=False, logMessage=self._on_log)
        except Exception:
            msg = self._last_message(0) or "no message"
            self.close()
            raise UserError(f"cannot instantiate FMU {self.path}: {msg}") from None

        vr = self._vr
        # Hot path: the C functions without argtypes, called with ready-made ctypes arguments,
        # which skips ctypes' per-call conversion (about half the overhead of FMPy's prototypes).
        # PYFUNCTYPE: the call keeps the interpreter lock (a few us of C). Releasing and
        # retaking it at every step resets the switch timer of any thread waiting for the
        # lock, which then starves (a 10 ms heartbeat thread went 70 ms without running).
        dll = self.slave.dll
        proto = ctypes.PYFUNCTYPE(ctypes.c_int)
        self._c_set, self._c_do, self._c_get = (proto((name, dll)) for name in
                                                ("fmi3SetFloat64", "fmi3DoStep", "fmi3GetFloat64"))
        self._inst = ctypes.c_void_p(self.slave.component)
        self._n3, self._n6 = ctypes.c_size_t(3), ctypes.c_size_t(6)
        self._c_t, self._c_dt = ctypes.c_double(0.0), ctypes.c_double(0.0)
        self._c_true = fmi3Boolean(True)
        self._vr_tau = (fmi3ValueReference * 3)(*(vr[n] for n in INPUTS))
        self._tau = (fmi3Float64 * 3)()
        self._vr_x = (fmi3ValueReference * 6)(*(vr[n] for n in STATE))
        self._x = (fmi3Float64 * 6)()
        self._x_np = np.ctypeslib.as_array(self._x)
        self._vr_y = (fmi3ValueReference * 9)(*(vr[n] for n in OUTPUTS))
        self._y = (fmi3Float64 * 9)()
        self._y_np = np.ctypeslib.as_array(self._y)
        self._vr_time = (fmi3ValueReference * 1)(vr["time"])
        self._t = (fmi3Float64 * 1)()
        self._flags = [fmi3Boolean() for _ in range(3)]
        self._last_time = fmi3Float64()
        self._do_refs = tuple(ctypes.byref(b) for b in self._flags) + (ctypes.byref(self._last_time),)
        self._c_dt.value = self.step_size
        self._k = 0
        self._t0 = 0.0

    def _on_log(self, env, status, category, message) -> None:
        # Called from C: must never raise.
        try:
            text = message.decode("utf-8", "replace") if message else ""
            cat = category.decode("utf-8", "replace") if category else ""
            self.log.append((int(status), cat, text))
            self._nlog += 1
            # Errors come back as UserError quoting the message; logging them loudly would say it twice.
            level = logging.WARNING if status in (1, 2) else logging.DEBUG
            _log.log(level, "FMU %s [%s]: %s", _STATUS[status] if 0 <= status < 5 else status, cat, text)
        except Exception:
            pass

    def _last_message(self, since: int) -> str:
        return self.log[-1][2] if self._nlog > since and self.log else ""

    def _refused(self, what: str, status: int, since: int):
        msg = self._last_message(since) or f"status {_STATUS[status] if 0 <= status < 5 else status}"
        return UserError(f"{what} refused by the FMU: {_one_line(msg)}")

    def _call(self, what: str, fn, *args) -> None:
        """A non-hot-path FMPy call, with FMU refusals turned into UserError."""
        from fmpy.fmi1 import FMICallException

        if self.slave is None:
            raise UserError("the FMU instance is closed")
        since = self._nlog
        try:
            fn(*args)
        except FMICallException as exc:
            raise self._refused(what, exc.status, since) from None

    # ---- trials --------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return self._t0 + self._k * self.step_size

    def reset(self, x0=None) -> np.ndarray:
        """Back to the start values, then this object's parameter overrides and x0; returns x (6,)."""
        x0 = self.x0 if x0 is None else self._check_x0(x0)
        s = self.slave
        self._call("fmi3Reset", s.reset)
        if self.params:
            self._call("setting parameters", s.setFloat64, [self._vr[n] for n in self.params],
                       list(self.params.values()))
        if x0 is not None:
            self._call("setting the start state", s.setFloat64, [self._vr[n] for n in START], list(x0))
        self._call("fmi3EnterInitializationMode", s.enterInitializationMode, None, 0.0)
        self._call("fmi3ExitInitializationMode", s.exitInitializationMode)
        self._k, self._t0 = 0, 0.0
        return self._read(self._vr_x, self._x, self._x_np, 6)

    def step(self, tau) -> np.ndarray:
        """Hold torques tau (3,) [N m] over one communication step; returns x (6,) after it."""
        try:
            t1, t2, t3 = tau
            ok = math.isfinite(t1) and math.isfinite(t2) and math.isfinite(t3)
        except (TypeError, ValueError):
            raise UserError(f"torque must be 3 numbers, got {tau!r}") from None
        if not ok:
            raise UserError(f"torque must be finite, got [{t1}, {t2}, {t3}]")
        if self.slave is None:
            raise UserError("the FMU instance is closed")
        buf, inst, since = self._tau, self._inst, self._nlog
        buf[0] = t1
        buf[1] = t2
        buf[2] = t3
        status = self._c_set(inst, self._vr_tau, self._n3, buf, self._n3)
        if status:
            raise self._refused("fmi3SetFloat64", status, since)
        self._c_t.value = self._t0 + self._k * self.step_size
        r = self._do_refs
        status = self._c_do(inst, self._c_t, self._c_dt, self._c_true, r[0], r[1], r[2], r[3])
        if status:
            raise self._refused("fmi3DoStep", status, since)
        self._k += 1
        status = self._c_get(inst, self._vr_x, self._n6, self._x, self._n6)
        if status:
            raise self._refused("fmi3GetFloat64", status, since)
        return self._x_np.copy()

    def outputs(self) -> np.ndarray:
        """All outputs now: q(3), qd(3), x_E, y_E, E_kin."""
        return self._read(self._vr_y, self._y, self._y_np, 9)

    def _read(self, vrs, buf, view, n) -> np.ndarray:
        if self.slave is None:
            raise UserError("the FMU instance is closed")
        since = self._nlog
        cn = ctypes.c_size_t(n)
        status = self._c_get(self._inst, vrs, cn, buf, cn)
        if status:
            raise self._refused("fmi3GetFloat64", status, since)
        return view.copy()

    # ---- snapshots ---------------------------------------------------------------------------
    def snapshot(self) -> bytes:
        """The FMU's complete state (state, inputs, parameters, time) as bytes."""
        from fmpy.fmi3 import fmi3FMUState

        s = self.slave
        holder = [fmi3FMUState()]

        def get():
            holder[0] = s.getFMUState()

        self._call("fmi3GetFMUState", get)
        try:
            out: list[bytes] = []
            self._call("fmi3SerializeFMUState", lambda: out.append(s.serializeFMUState(holder[0])))
            return out[0]
        finally:
            s.freeFMUState(holder[0])

    def restore(self, blob: bytes) -> None:
        """Return to a state from snapshot() (of an instance of the same FMU build)."""
        if not isinstance(blob, (bytes, bytearray, memoryview)):
            raise UserError(f"restore needs the bytes from snapshot(), got {type(blob).__name__}")
        s = self.slave
        holder = []
        self._call("fmi3DeserializeFMUState", lambda: holder.append(s.deserializeFMUState(bytes(blob))))
        try:
            self._call("fmi3SetFMUState", s.setFMUState, holder[0])
        finally:
            s.freeFMUState(holder[0])
        self._t0 = float(self._read(self._vr_time, self._t, np.ctypeslib.as_array(self._t), 1)[0])
        self._k = 0

    # ---- lifetime ------------------------------------------------------------------------------
    def close(self) -> None:
        """Free the instance, unload the library and delete the extracted files (idempotent)."""
        slave, self.slave = self.slave, None
        if slave is not None:
            try:
                if getattr(slave, "component", None):
                    slave.freeInstance()
                else:
                    slave.freeLibrary()
            except Exception:
                pass
        tmp, self._tmpdir = self._tmpdir, None
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)

    def __enter__(self) -> "ArmFMU":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        state = "closed" if self.slave is None else f"t={self.time:.6g}s"
        return f"ArmFMU({str(self.path)!r}, step={self.step_size}, params={self.params}, {state})"
