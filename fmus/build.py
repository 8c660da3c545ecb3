"""Build the three-link-arm FMU (FMI 3.0 Co-Simulation) from its C sources and plants/params.py.

    ensure_fmu() -> Path               the FMU; built first if missing or stale (file-locked)
    build_fmu(force=False) -> Path     the same, or always rebuild with force=True

Both take keyword-only `sources`, `output` and `work_dir` to build elsewhere (tests do).

One list: `modelDescription.xml` and the C header `arm_params.h` are generated here at
build time from `plants.params` (PARAMETERS with their range rules, TRUE, X0); neither is
committed. The C code refers to parameters as `ARM_P_<name>`, so renaming one in params.py
without updating model.c fails to compile instead of drifting silently; its range check
reads `arm_param_bound[]`, so the FMU refuses exactly what ArmParams refuses.

Value references (stable; docs/fmu.md): time 0, inputs tau1..3 = 1..3, outputs 10..18
(q1..3, qd1..3, x_E, y_E, E_kin), physical parameters 100 + index in PARAMETERS order,
start state q0_1..3 = 200..202, qd0_1..3 = 203..205.

Staleness: sha256 over the C sources, plants/params.py, this file and the FMPy version
(FMPy supplies the FMI headers and the CMake project), stored inside the .fmu as
`extra/hil-oc/build-inputs.sha256`. The instantiation token is derived from it, so a
binary and a model description from different builds refuse to work together.

Steps: assemble the source FMU in `<work_dir>/fmu`, compile it with FMPy's CMake build
(`fmpy.build.build_platform_binary`, run in a child process so that its output goes to
`<work_dir>/build.log`), zip to a temporary file, validate with `fmpy.validation`, then
rename into place atomically.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import subprocess
import sys
import time
import uuid
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path
from typing import Callable, Optional

import plants.params as params_module
from plants.errors import UserError
from plants.params import BOUNDS, PARAMETERS, TRUE, X0

FMUS_DIR = Path(__file__).resolve().parent
SOURCE_DIR = Path(params_module.__file__).resolve().parent / "fmu" / "three_link_arm"
FMU_PATH = FMUS_DIR / "three_link_arm.fmu"
BUILD_DIR = FMUS_DIR / ".build"

MODEL_IDENTIFIER = "three_link_arm"
INTERNAL_STEP = 1e-4  # s, fixed RK4 step inside the FMU
HASH_MEMBER = "extra/hil-oc/build-inputs.sha256"

# Value-reference layout, shared by modelDescription.xml and arm_params.h.
VR_TIME = 0
VR_TAU = 1
VR_Y = 10
VR_PARAM = 100
VR_Q0 = 200
VR_QD0 = 203

INPUT_NAMES = ("tau1", "tau2", "tau3")
OUTPUTS = (  # name, unit, description
    ("q1", "rad", "angle of joint 1 (link 1 against the base)"),
    ("q2", "rad", "angle of joint 2 (link 2 against link 1)"),
    ("q3", "rad", "angle of joint 3 (link 3 against link 2)"),
    ("qd1", "rad/s", "angular velocity of joint 1"),
    ("qd2", "rad/s", "angular velocity of joint 2"),
    ("qd3", "rad/s", "angular velocity of joint 3"),
    ("x_E", "m", "end-effector position, x"),
    ("y_E", "m", "end-effector position, y"),
    ("E_kin", "J", "kinetic energy"),
)
START_NAMES = ("q0_1", "q0_2", "q0_3", "qd0_1", "qd0_2", "qd0_3")
# C codes of plants.params.BOUNDS, as ARM_BOUND_<NAME> in arm_params.h.
BOUND_CODES = {"any": 0, "positive": 1, "nonneg": 2}

# SI base-unit exponents of every unit that may appear; a new unit in params.py needs a line here.
BASE_UNITS: dict[str, dict[str, int]] = {
    "s": {"s": 1},
    "m": {"m": 1},
    "kg": {"kg": 1},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "kg.m2": {"kg": 1, "m": 2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "J": {"kg": 1, "m": 2, "s": -2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
}


# ---- the one list, as variables ----------------------------------------------------------

def variables() -> list[dict]:
    """Every FMU variable: name, valueReference, causality, variability, initial, unit, start, description."""
    if len(PARAMETERS) >= VR_Q0 - VR_PARAM:
        raise RuntimeError("too many parameters for the value-reference layout")
    out: list[dict] = [dict(name="time", valueReference=VR_TIME, causality="independent",
                            variability="continuous", unit="s", description="simulation time")]
    for j, name in enumerate(INPUT_NAMES):
        out.append(dict(name=name, valueReference=VR_TAU + j, causality="input", variability="continuous",
                        unit="N.m", start=0.0, description=f"motor torque of joint {j + 1}"))
    for j, (name, unit, desc) in enumerate(OUTPUTS):
        out.append(dict(name=name, valueReference=VR_Y + j, causality="output", variability="continuous",
                        initial="calculated", unit=unit, description=desc))
    defaults = TRUE.as_dict()
    for i, p in enumerate(PARAMETERS):
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", p.name):
            raise RuntimeError(f"parameter name {p.name!r} is not a C identifier")
        out.append(dict(name=p.name, valueReference=VR_PARAM + i, causality="parameter", variability="fixed",
                        initial="exact", unit=p.unit, start=defaults[p.name], description=p.description))
    starts = [float(v) for v in X0]
    for j, name in enumerate(START_NAMES):
        joint = j % 3 + 1
        what = f"start angle of joint {joint}" if j < 3 else f"start angular velocity of joint {joint}"
        out.append(dict(name=name, valueReference=VR_Q0 + j, causality="parameter", variability="fixed",
                        initial="exact", unit="rad" if j < 3 else "rad/s", start=starts[j], description=what))
    for v in out:
        if v["unit"] not in BASE_UNITS:
            raise RuntimeError(f"unit {v['unit']!r} of {v['name']} has no base-unit definition in fmus/build.py")
    return out


def _num(x: float) -> str:
    return repr(float(x))  # shortest round-trip form: the FMU default equals the Python float


def model_description_xml(token: str) -> str:
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "3.0",
        "modelName": MODEL_IDENTIFIER,
        "description": "Planar three-link torque-controlled arm (hil-oc plant; docs/physics.md)",
        "generationTool": "hil-oc fmus/build.py",
        "instantiationToken": token,
        "variableNamingConvention": "flat",
    })
    ET.SubElement(root, "CoSimulation", {
        "modelIdentifier": MODEL_IDENTIFIER,
        "canGetAndSetFMUState": "true",
        "canSerializeFMUState": "true",
        "canHandleVariableCommunicationStepSize": "true",
        "fixedInternalStepSize": _num(INTERNAL_STEP),
        "hasEventMode": "false",
    })
    var_list = variables()
    units = ET.SubElement(root, "UnitDefinitions")
    for name in sorted({v["unit"] for v in var_list}):
        ET.SubElement(ET.SubElement(units, "Unit", {"name": name}), "BaseUnit",
                      {k: str(e) for k, e in BASE_UNITS[name].items()})
    cats = ET.SubElement(root, "LogCategories")
    ET.SubElement(cats, "Category", {"name": "logStatusError", "description": "refused calls and why"})
    ET.SubElement(cats, "Category", {"name": "logStatusWarning", "description": "warnings"})
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0", "stopTime": "4", "stepSize": "0.001"})
    mv = ET.SubElement(root, "ModelVariables")
    for v in var_list:
        attrs = {"name": v["name"], "valueReference": str(v["valueReference"]),
                 "description": v["description"], "causality": v["causality"],
                 "variability": v["variability"]}
        if "initial" in v:
            attrs["initial"] = v["initial"]
        attrs["unit"] = v["unit"]
        if "start" in v:
            attrs["start"] = _num(v["start"])
        ET.SubElement(mv, "Float64", attrs)
    ms = ET.SubElement(root, "ModelStructure")
    outputs = [v for v in var_list if v["causality"] == "output"]
    for v in outputs:
        ET.SubElement(ms, "Output", {"valueReference": str(v["valueReference"])})
    for v in outputs:  # initial="calculated" outputs are initial unknowns
        ET.SubElement(ms, "InitialUnknown", {"valueReference": str(v["valueReference"])})
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def build_description_xml(c_files: list[str]) -> str:
    root = ET.Element("fmiBuildDescription", {"fmiVersion": "3.0"})
    cfg = ET.SubElement(root, "BuildConfiguration", {"modelIdentifier": MODEL_IDENTIFIER})
    fs = ET.SubElement(cfg, "SourceFileSet", {"language": "C99"})
    for name in c_files:
        ET.SubElement(fs, "SourceFile", {"name": name})
    ET.SubElement(cfg, "Library", {"name": "m", "external": "true",
                                   "description": "C math library (link with -lm on POSIX)"})
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def c_header(token: str) -> str:
    defaults = TRUE.as_dict()
    names = [p.name for p in PARAMETERS]
    if set(BOUND_CODES) != set(BOUNDS):
        raise RuntimeError(f"BOUND_CODES in fmus/build.py does not cover plants.params.BOUNDS {BOUNDS}")

    def strs(xs):
        return ", ".join(f'"{x}"' for x in xs)

    lines = [
        "/* Generated by fmus/build.py from plants/params.py: do not edit, do not commit. */",
        "#ifndef ARM_PARAMS_H",
        "#define ARM_PARAMS_H",
        "",
        f'#define ARM_INSTANTIATION_TOKEN "{token}"',
        f"#define ARM_INTERNAL_STEP {_num(INTERNAL_STEP)}",
        f"#define ARM_VR_TIME {VR_TIME}",
        f"#define ARM_VR_TAU {VR_TAU}",
        f"#define ARM_VR_Y {VR_Y}",
        f"#define ARM_VR_PARAM {VR_PARAM}",
        f"#define ARM_VR_Q0 {VR_Q0} /* q0_1..3, then qd0_1..3 at {VR_QD0}.. */",
        f"#define ARM_N_PARAMS {len(names)}",
        *[f"#define ARM_BOUND_{b.upper()} {code}" for b, code in BOUND_CODES.items()],
        "",
        "enum {",
        *[f"    ARM_P_{n} = {i}," for i, n in enumerate(names)],
        "};",
        "",
        f"static const char *const arm_param_name[ARM_N_PARAMS] = {{{strs(names)}}};",
        "static const double arm_param_default[ARM_N_PARAMS] = {",
        *[f"    {_num(defaults[n])}, /* {n} */" for n in names],
        "};",
        "static const int arm_param_bound[ARM_N_PARAMS] = {",
        *[f"    ARM_BOUND_{p.bound.upper()}, /* {p.name} */" for p in PARAMETERS],
        "};",
        f"static const char *const arm_input_name[3] = {{{strs(INPUT_NAMES)}}};",
        f"static const char *const arm_output_name[9] = {{{strs(o[0] for o in OUTPUTS)}}};",
        f"static const char *const arm_start_name[6] = {{{strs(START_NAMES)}}};",
        "static const double arm_start_default[6] = {"
        + ", ".join(_num(v) for v in X0) + "};",
        "",
        "#endif",
        "",
    ]
    return "\n".join(lines)


# ---- staleness ---------------------------------------------------------------------------

def _source_files(sources: Path) -> list[Path]:
    files = sorted(p for p in sources.iterdir() if p.is_file() and not p.name.startswith("."))
    if not any(p.suffix == ".c" for p in files):
        raise UserError(f"no C sources in {sources}")
    return files


def inputs_hash(sources: Path | None = None) -> str:
    """sha256 of everything the FMU is made from: C sources, params.py, this generator, FMPy version."""
    import fmpy

    sources = Path(sources) if sources else SOURCE_DIR
    h = hashlib.sha256()
    items = [(f"sources/{p.name}", p.read_bytes()) for p in _source_files(sources)]
    items.append(("plants/params.py", Path(params_module.__file__).read_bytes()))
    items.append(("fmus/build.py", Path(__file__).read_bytes()))
    items.append(("fmpy", fmpy.__version__.encode()))
    for name, data in items:
        h.update(name.encode() + b"\0" + len(data).to_bytes(8, "little") + data)
    return h.hexdigest()


def stored_hash(fmu: Path) -> str | None:
    """The inputs hash recorded in a built .fmu, or None if absent or unreadable."""
    try:
        with zipfile.ZipFile(fmu) as zf:
            return zf.read(HASH_MEMBER).decode().strip()
    except (OSError, KeyError, zipfile.BadZipFile, UnicodeDecodeError):
        return None


def is_stale(fmu: Path | None = None, sources: Path | None = None) -> bool:
    fmu = Path(fmu) if fmu else FMU_PATH
    return stored_hash(fmu) != inputs_hash(sources)


# ---- building ------------------------------------------------------------------------------

@contextlib.contextmanager
def _file_lock(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        try:
            import fcntl
        except ImportError:  # not POSIX: no cross-process lock (this project targets Linux)
            yield
            return
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _default_work_dir(output: Path) -> Path:
    return BUILD_DIR if output == FMU_PATH else output.parent / f".{output.stem}.build"


def _first_error(log: Path) -> str:
    try:
        text = log.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    for pattern in (r"\berror\b", r"Error", r"Traceback"):
        for line in text:
            if re.search(pattern, line):
                return line.strip()[:300]
    return text[-1].strip()[:300] if text else ""


def _compile(unzipdir: Path, cmake_dir: Path, log: Path) -> None:
    env = dict(os.environ)
    # The venv's bin holds the PyPI cmake; put it first even when the venv is not activated.
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    if not shutil.which("cmake", path=env["PATH"]):
        raise UserError("cannot build the FMU: cmake not found on PATH (pip install cmake)")
    code = ("import sys; from fmpy.build import build_platform_binary; "
            "build_platform_binary(sys.argv[1], sys.argv[2], all_warnings=True, "
            "cmake_options={'CMAKE_C_STANDARD_LIBRARIES:STRING': '-lm'})")
    with open(log, "w") as fh:
        try:
            rc = subprocess.run([sys.executable, "-c", code, str(unzipdir), str(cmake_dir)],
                                stdout=fh, stderr=subprocess.STDOUT, env=env, timeout=600).returncode
        except subprocess.TimeoutExpired:
            raise UserError(f"FMU build timed out after 600 s; log: {log}") from None
    if rc != 0:
        detail = _first_error(log)
        raise UserError(f"FMU build failed: {detail} (full log: {log})" if detail
                        else f"FMU build failed (full log: {log})")


def _build(sources: Path, output: Path, work_dir: Path, digest: str) -> None:
    token = "{" + str(uuid.UUID(hex=digest[:32])) + "}"
    files = _source_files(sources)
    assemble(output, work_dir, digest, files, generated={"arm_params.h": c_header(token)},
             build_description=build_description_xml([p.name for p in files if p.suffix == ".c"]),
             model_description=model_description_xml(token), model_identifier=MODEL_IDENTIFIER, what="FMU")


def assemble(output: Path, work_dir: Path, digest: str, files: list[Path], *, generated: dict[str, str],
             build_description: str, model_description: str, model_identifier: str, what: str,
             members: dict[str, str] | None = None, check: Optional[Callable[[Path], list[str]]] = None) -> None:
    """An FMU from C sources, for both FMUs: its folder staged in `work_dir` (the sources, the
    generated headers, buildDescription.xml, modelDescription.xml, further `members` and the
    inputs' hash), `check`ed, compiled with cmake, then packaged to `output`."""
    import fmpy

    unzipdir, cmake_dir, log = work_dir / "fmu", work_dir / "cmake", work_dir / "build.log"
    for d in (unzipdir, cmake_dir):
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir(parents=True)
    src_out = unzipdir / "sources"
    src_out.mkdir()
    for p in files:
        shutil.copy2(p, src_out / p.name)
    for name, text in generated.items():
        (src_out / name).write_text(text)
    (src_out / "buildDescription.xml").write_text(build_description)
    (unzipdir / "modelDescription.xml").write_text(model_description)
    for rel, text in {**(members or {}), HASH_MEMBER: digest + "\n"}.items():
        (unzipdir / rel).parent.mkdir(parents=True, exist_ok=True)
        (unzipdir / rel).write_text(text)
    problems = check(unzipdir) if check is not None else []
    if problems:
        raise UserError(f"{what}: {problems[0]}" + (f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""))

    _compile(unzipdir, cmake_dir, log)
    binary = unzipdir / "binaries" / fmpy.platform_tuple / (model_identifier + fmpy.sharedLibraryExtension)
    if not binary.is_file():
        raise UserError(f"{what} build produced no binary {binary} (full log: {log})")
    package(unzipdir, output, work_dir, what)


def package(unzipdir: Path, output: Path, work_dir: Path, what: str) -> None:
    """Zip a built FMU's folder to `output`, validated by FMPy first; `output` appears whole
    or not at all (written beside, then renamed)."""
    from fmpy.validation import validate_fmu

    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = work_dir / f"{output.name}.tmp-{os.getpid()}"  # same file system, git-ignored if left behind
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
            for path in sorted(unzipdir.rglob("*")):
                if path.is_file():
                    zf.write(path, path.relative_to(unzipdir).as_posix())
        problems = validate_fmu(str(tmp))
        if problems:
            raise UserError(f"built {what} fails validation: {problems[0]}"
                            + (f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""))
        os.replace(tmp, output)
    finally:
        tmp.unlink(missing_ok=True)


def build_fmu_report(force: bool = False, *, sources: Path | None = None, output: Path | None = None,
                     work_dir: Path | None = None) -> tuple[Path, float | None]:
    """Like build_fmu, also returning the build time in seconds (None if it was up to date)."""
    sources = Path(sources).resolve() if sources else SOURCE_DIR
    output = Path(output).resolve() if output else FMU_PATH
    work_dir = Path(work_dir) if work_dir else _default_work_dir(output)
    if not force and output.is_file() and stored_hash(output) == inputs_hash(sources):
        return output, None  # fast path: no lock needed to read a complete file
    with _file_lock(work_dir / "build.lock"):
        digest = inputs_hash(sources)
        if not force and output.is_file() and stored_hash(output) == digest:
            return output, None  # another process built it while we waited
        t0 = time.perf_counter()
        _build(sources, output, work_dir, digest)
        return output, time.perf_counter() - t0


def build_fmu(force: bool = False, *, sources: Path | None = None, output: Path | None = None,
              work_dir: Path | None = None) -> Path:
    """Build the FMU if it is missing or stale (always with force=True); returns its path."""
    return build_fmu_report(force, sources=sources, output=output, work_dir=work_dir)[0]


def ensure_fmu(*, sources: Path | None = None, output: Path | None = None,
               work_dir: Path | None = None) -> Path:
    """The FMU's path, building it first if it is missing or its inputs changed."""
    return build_fmu(False, sources=sources, output=output, work_dir=work_dir)
