"""The arm FMU file, checked before anything of it is loaded.

What "one of ours" means (read_arm_model_description): a complete zip archive (truncated,
empty and random files are named as such), a modelDescription.xml of FMI 3.0 Co-Simulation
(an FMI 2.0 FMU is called one), every variable of fmus/build.py's value-reference layout with
its valueReference, causality and type (the first mismatch is named), and a binary for this
platform that is a complete ELF file. The shared library never reaches dlopen in this process
unchecked: a truncated one would die of SIGBUS there, so besides the ELF check a short-lived
child process loads it first and a signal there refuses it. That verdict is cached per FMU
file version (path, mtime, size), so only the first ArmFMU of a file in a process pays
(~12 ms); later ones add ~0.5 ms, and reset/step nothing.
"""
from __future__ import annotations

import io
import signal
import struct
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path


from fmus import build as _build
from plants.errors import UserError
from plants.params import PARAMETERS

_EXPECTED = "an FMI 3.0 Co-Simulation FMU (a zip archive) built by fmus/build.py"


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def expected_layout() -> list[tuple[str, int, str, str]]:
    """(name, valueReference, causality, type) of every variable the harness uses, in order."""

    b = _build
    out = [("time", b.VR_TIME, "independent", "Float64")]
    out += [(n, b.VR_TAU + j, "input", "Float64") for j, n in enumerate(b.INPUT_NAMES)]
    out += [(o[0], b.VR_Y + j, "output", "Float64") for j, o in enumerate(b.OUTPUTS)]
    out += [(p.name, b.VR_PARAM + i, "parameter", "Float64") for i, p in enumerate(PARAMETERS)]
    out += [(n, b.VR_Q0 + j, "parameter", "Float64") for j, n in enumerate(b.START_NAMES)]
    return out


def _layout_mismatch(md, layout=None) -> str | None:
    """The first way `md`'s variables differ from `layout` (default expected_layout()), as
    'variable q1: ...'; or None."""
    by_name: dict[str, list] = {}
    by_vr: dict[int, list] = {}
    for v in md.modelVariables:
        by_name.setdefault(v.name, []).append(v)
        by_vr.setdefault(v.valueReference, []).append(v)
    for name, vr, causality, typ in (layout if layout is not None else expected_layout()):
        found = by_name.get(name, [])
        if not found:
            return f"variable {name}: missing"
        if len(found) > 1:
            return f"variable {name}: declared {len(found)} times, expected once"
        v = found[0]
        if v.valueReference != vr:
            return f"variable {name}: valueReference {v.valueReference}, expected {vr}"
        if v.causality != causality:
            return f"variable {name}: causality {v.causality}, expected {causality}"
        if v.type != typ:
            return f"variable {name}: type {v.type}, expected {typ}"
        others = [o.name for o in by_vr[vr] if o is not v]
        if others:
            return f"variable {others[0]}: valueReference {vr}, which is {name}'s"
    return None


def _nbytes(n: int) -> str:
    return "1 byte" if n == 1 else f"{n} bytes"


def _check_zip(path: Path, data: bytes, expected: str = _EXPECTED) -> None:
    """Refuse anything that is not a complete zip archive, saying what it looks like instead."""
    if not data:
        raise UserError(f"not an FMU: {path} is empty (0 bytes); expected {expected}")
    if not zipfile.is_zipfile(io.BytesIO(data)):
        head = data[:4]
        if head == b"PK\x03\x04"[:len(head)]:  # begins like a zip archive, has no end
            raise UserError(f"not an FMU: {path} is a truncated or corrupt zip archive ({_nbytes(len(data))}, "
                            f"no end-of-archive record); expected {expected} (copy or rebuild it)")
        raise UserError(f"not an FMU: {path} is not a zip archive ({_nbytes(len(data))} starting with "
                        f"{head.hex()}); expected {expected}")


def _check_fmi_version(path: Path, xml: bytes, expected: str = _EXPECTED) -> None:
    """Read fmiVersion ourselves: FMPy's FMI 3 reader fails on other versions with nonsense."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise UserError(f"modelDescription.xml in {path} is not well-formed XML ({_one_line(exc)}); "
                        f"expected {expected}") from None
    if root.tag != "fmiModelDescription":
        raise UserError(f"modelDescription.xml in {path} has root element <{root.tag}>, expected "
                        "<fmiModelDescription>")
    version = root.get("fmiVersion")
    if version is None:
        raise UserError(f"modelDescription.xml in {path} declares no fmiVersion; "
                        "FMI 3.0 Co-Simulation is expected")
    if not version.startswith("3."):
        major = version.split(".")[0]
        what = f"an FMI {version} FMU" if major in ("1", "2") else f"an FMU of fmiVersion {version!r}"
        raise UserError(f"{path} is {what}; FMI 3.0 Co-Simulation is expected")
    if root.find("CoSimulation") is None:
        kinds = " and ".join(k for k in ("ModelExchange", "ScheduledExecution") if root.find(k) is not None)
        raise UserError(f"{path} is an FMI {version} FMU without Co-Simulation"
                        + (f" ({kinds} only)" if kinds else "") + "; FMI 3.0 Co-Simulation is expected")


# ---- the shared library, checked before anything loads it into this process ------------------

# ELF e_machine and class per FMI platform-tuple architecture (the ones this harness may meet)
_ELF_MACHINE = {"x86_64": (62, 2), "aarch64": (183, 2), "x86": (3, 1), "i686": (3, 1)}


def elf_problem(data: bytes, arch: str | None = None) -> str | None:
    """Why `data` is not a complete ELF shared library (for `arch`), or None.

    Complete means: the ELF header, the program headers, every segment's file bytes, the
    section headers and every section with file contents lie inside the file. A truncated
    library fails this; loading one anyway ends in SIGBUS when the loader touches a page
    past the end of the file.
    """
    n = len(data)
    if n < 16 or data[:4] != b"\x7fELF":
        return f"not an ELF file ({_nbytes(n)} starting with {data[:4].hex()})"
    cls, enc = data[4], data[5]
    if cls not in (1, 2) or enc not in (1, 2):
        return f"unknown ELF class {cls} or byte order {enc}"
    e = "<" if enc == 1 else ">"
    ehsize = 64 if cls == 2 else 52
    if n < ehsize:
        return f"truncated inside its ELF header ({n} of {ehsize} bytes)"
    if cls == 2:
        (e_type, e_machine, _, _, e_phoff, e_shoff, _, _, e_phentsize, e_phnum,
         e_shentsize, e_shnum, _) = struct.unpack_from(e + "HHIQQQIHHHHHH", data, 16)
        ph_fmt, ph_size, sh_fmt, sh_size = e + "IIQQQQQQ", 56, e + "IIQQQQIIQQ", 64
    else:
        (e_type, e_machine, _, _, e_phoff, e_shoff, _, _, e_phentsize, e_phnum,
         e_shentsize, e_shnum, _) = struct.unpack_from(e + "HHIIIIIHHHHHH", data, 16)
        ph_fmt, ph_size, sh_fmt, sh_size = e + "IIIIIIII", 32, e + "IIIIIIIIII", 40
    if e_type != 3:
        return f"ELF type {e_type}, expected 3 (shared object)"
    want = _ELF_MACHINE.get(arch or "")
    if want and (e_machine, cls) != want:
        return f"built for ELF machine {e_machine} ({8 * 4 * cls}-bit), expected {want[0]} for {arch}"
    if e_phnum == 0 or e_phentsize < ph_size:
        return "no program headers"
    end = e_phoff + e_phnum * e_phentsize
    if end > n:
        return f"truncated: its program headers end at byte {end} but the file has {n} bytes"
    for i in range(e_phnum):
        f = struct.unpack_from(ph_fmt, data, e_phoff + i * e_phentsize)
        p_type, offset, filesz = (f[0], f[2], f[5]) if cls == 2 else (f[0], f[1], f[4])
        if p_type != 0 and offset + filesz > n:
            return f"truncated: segment {i} ends at byte {offset + filesz} but the file has {n} bytes"
    if e_shoff:
        if e_shentsize < sh_size:
            return f"section header size {e_shentsize}, expected {sh_size}"
        if e_shnum == 0:  # more than 0xff00 sections: the count is in section 0's sh_size
            if e_shoff + sh_size > n:
                return f"truncated: its section headers end past byte {n}, the end of the file"
            e_shnum = struct.unpack_from(sh_fmt, data, e_shoff)[5]
        end = e_shoff + e_shnum * e_shentsize
        if end > n:
            return f"truncated: its section headers end at byte {end} but the file has {n} bytes"
        for i in range(e_shnum):
            f = struct.unpack_from(sh_fmt, data, e_shoff + i * e_shentsize)
            sh_type, offset, size = f[1], f[4], f[5]
            if sh_type not in (0, 8) and offset + size > n:  # SHT_NULL, SHT_NOBITS have no bytes
                return f"truncated: section {i} ends at byte {offset + size} but the file has {n} bytes"
    return None


_LOAD_PROBE = "import ctypes, sys; ctypes.CDLL(sys.argv[1])"
_LOAD_TIMEOUT = 30.0
_load_verdicts: dict[tuple, str | None] = {}  # (fmu path, mtime_ns, size, member CRC) -> problem or None


def _probe_load(library: Path) -> str | None:
    """Load `library` in a short-lived child process: why that failed, or None."""
    try:
        r = subprocess.run([sys.executable, "-I", "-S", "-c", _LOAD_PROBE, str(library)],
                           stdin=subprocess.DEVNULL, capture_output=True, timeout=_LOAD_TIMEOUT)
    except subprocess.TimeoutExpired:
        return f"loading it did not finish within {_LOAD_TIMEOUT:g} s in a test process"
    except OSError as exc:
        return f"cannot start a test process to load it: {_one_line(exc)}"
    if r.returncode < 0:
        try:
            name = signal.Signals(-r.returncode).name
        except ValueError:
            name = f"signal {-r.returncode}"
        return f"loading it killed a test process with {name}"
    if r.returncode:
        lines = r.stderr.decode("utf-8", "replace").strip().splitlines()
        return "it does not load: " + (_one_line(lines[-1]) if lines else f"exit status {r.returncode}")
    return None


def _verify_library(key: tuple, library: Path) -> str | None:
    """_probe_load, cached per FMU file version: the cost is paid once per process and file."""
    if key not in _load_verdicts:
        _load_verdicts[key] = _probe_load(library)
    return _load_verdicts[key]


# ---- the model description -----------------------------------------------------------------

class _FMUFile:
    """An FMU file read once and checked: its bytes, model description and binary member.
    `layout` (name, valueReference, causality, type) is what its reader needs (default the
    arm FMU's, expected_layout()), `kind` and `source` name it in errors; `internal_step`:
    it must declare fixedInternalStepSize (the arm FMU's runtime steps by it)."""

    def __init__(self, path: Path, layout=None, kind: str = "a three-link-arm FMU of this project",
                 source: str = "fmus/build.py", internal_step: bool = True):
        import fmpy
        from fmpy import read_model_description
        if not path.exists():
            raise UserError(f"FMU not found: {path}")
        if not path.is_file():
            raise UserError(f"not an FMU file: {path}")
        try:
            st = path.stat()
            data = path.read_bytes()  # one snapshot: every check and the extraction see the same bytes
        except OSError as exc:
            raise UserError(f"cannot read FMU {path}: {_one_line(exc)}") from None
        expected = f"an FMI 3.0 Co-Simulation FMU (a zip archive) built by {source}"
        _check_zip(path, data, expected)
        try:
            with zipfile.ZipFile(io.BytesIO(data)) as zf:
                infos = {i.filename: i for i in zf.infolist()}
                bad = zf.testzip()
                if bad is not None:
                    raise UserError(f"corrupt FMU {path}: member {bad} fails its CRC check")
                if "modelDescription.xml" not in infos:
                    near = [n for n in infos if n.lower().rsplit("/", 1)[-1] == "modeldescription.xml"]
                    hint = (f" (found {near[0]}: zip the FMU's contents, not its folder)"
                            if near and "/" in near[0] else f" (found {near[0]})" if near else "")
                    raise UserError(f"{path} has no modelDescription.xml at its root{hint}; expected {expected}")
                xml = self.xml = zf.read("modelDescription.xml")
                _check_fmi_version(path, xml, expected)
                md = read_model_description(io.BytesIO(data), validate=False)
                if md.coSimulation is None:
                    raise UserError(f"{path} is an FMI {md.fmiVersion} FMU without Co-Simulation; "
                                    "FMI 3.0 Co-Simulation is expected")
                ext = fmpy.sharedLibraryExtension
                binary = f"binaries/{fmpy.platform_tuple}/{md.coSimulation.modelIdentifier}{ext}"
                lib = zf.read(binary) if binary in infos else None
        except UserError:
            raise
        except Exception as exc:  # zipfile, lxml and FMPy raise many kinds
            raise UserError(f"cannot read FMU {path}: {_one_line(exc)}") from None
        layout = list(layout() if callable(layout) else layout) if layout is not None else expected_layout()
        have = {v.name for v in md.modelVariables}
        missing = [n for n, *_ in layout if n not in have]
        if missing:
            raise UserError(f"{path} is not {kind}: missing variables "
                            + ", ".join(missing[:8]) + (" ..." if len(missing) > 8 else ""))
        mismatch = _layout_mismatch(md, layout)
        if mismatch:
            raise UserError(f"{path} does not have the variable layout of {source}: {mismatch}")
        if lib is None:
            raise UserError(f"{path} has no binary for this platform ({binary})")
        if ext == ".so":
            try:
                problem = elf_problem(lib, fmpy.platform_tuple.split("-")[0])
            except struct.error:  # not expected after the bounds checks; refuse rather than leak
                problem = "corrupt: unreadable ELF headers"
            if problem:
                raise UserError(f"{path}: {binary} is {problem}; expected a complete shared library "
                                "(rebuild the FMU)")
        if internal_step and not md.coSimulation.fixedInternalStepSize:
            raise UserError(f"{path} declares no fixedInternalStepSize")
        self.path, self.data, self.md, self.binary = path, data, md, binary
        self.key = (str(path.resolve()), st.st_mtime_ns, st.st_size, infos[binary].CRC)


def checked_fmu(path: Path, layout=None, kind: str = "a three-link-arm FMU of this project",
                source: str = "fmus/build.py", internal_step: bool = True) -> _FMUFile:
    """The FMU file at `path` checked as `_FMUFile` does (`.data`: its bytes, `.md`, `.xml`:
    its modelDescription.xml, `.binary`, `.key`); `library_problem(fmu, extracted)` then
    loads its library in a child process first."""
    return _FMUFile(Path(path), layout, kind, source, internal_step)


def library_problem(fmu: _FMUFile, library: Path) -> str | None:
    """Why the extracted shared library of a checked FMU would not load (a child process
    tries first, once per file version), or None."""
    return _verify_library(fmu.key, library)


def read_arm_model_description(path: Path):
    """The model description of an arm FMU at `path`, checked to be one of ours.

    Checked: a complete zip archive, FMI 3.0 Co-Simulation, every variable the harness uses
    with the valueReference, causality and type of fmus/build.py's layout, and a complete
    (untruncated) binary for this platform. Anything else is a one-line UserError.
    """
    return _FMUFile(Path(path)).md
