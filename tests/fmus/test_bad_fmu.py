"""Bad FMU files give one clear UserError naming the file and what was expected: never a
traceback, a crash of this process, or silent acceptance. Each bad file is made in tmp_path
from the project's real FMU (fmus.build.ensure_fmu()).
"""
from __future__ import annotations

import random
import struct
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest

import fmus.fmu_file as fmu_file
from fmus.build import ensure_fmu
from fmus.runtime import ArmFMU
from plants.errors import UserError

MD = "modelDescription.xml"


@pytest.fixture(scope="module")
def real_fmu() -> Path:
    return ensure_fmu()


@pytest.fixture
def no_load_here(monkeypatch):
    """Fail the test (instead of killing the process) if anything gets as far as loading the library."""
    import fmpy.fmi3

    def refuse(*args, **kwargs):
        raise AssertionError("the library was loaded in the test process")

    monkeypatch.setattr(fmpy.fmi3, "FMU3Slave", refuse)


def refused(path: Path, **kwargs) -> str:
    with pytest.raises(UserError) as exc:
        ArmFMU(path, **kwargs)
    msg = str(exc.value)
    assert msg and "\n" not in msg, msg
    assert str(path) in msg, msg
    return msg


def binary_member(zf: zipfile.ZipFile) -> str:
    [name] = [n for n in zf.namelist() if n.startswith("binaries/")]
    return name


def rewrite(src: Path, out: Path, *, drop=(), md=None, binary=None) -> Path:
    """A copy of the FMU `src` at `out`, without the members in `drop`, the model description
    passed through md(root) (an ElementTree root, changed in place) and the binary through binary(bytes)."""
    with zipfile.ZipFile(src) as zs, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zd:
        lib = binary_member(zs)
        for item in zs.infolist():
            data = zs.read(item)
            if item.filename in drop:
                continue
            if item.filename == MD and md is not None:
                root = ET.fromstring(data)
                md(root)
                data = ET.tostring(root, encoding="utf-8", xml_declaration=True)
            if item.filename == lib and binary is not None:
                data = binary(data)
            zd.writestr(item, data)
    return out


def variable(root, name):
    [v] = [v for v in root.find("ModelVariables") if v.get("name") == name]
    return v


# ---- the archive ----------------------------------------------------------------------------------

def test_truncated_fmu(tmp_path, real_fmu, no_load_here):
    data = real_fmu.read_bytes()
    for cut in (1, 4, 30, 1000, len(data) // 2, len(data) - 22, len(data) - 1):
        short = tmp_path / f"cut{cut}.fmu"
        short.write_bytes(data[:cut])
        msg = refused(short)
        assert "is a truncated or corrupt zip archive" in msg and "expected an FMI 3.0 Co-Simulation FMU" in msg


def test_empty_file(tmp_path, no_load_here):
    empty = tmp_path / "empty.fmu"
    empty.write_bytes(b"")
    msg = refused(empty)
    assert "is empty (0 bytes); expected an FMI 3.0 Co-Simulation FMU" in msg


def test_random_bytes(tmp_path, no_load_here):
    junk = tmp_path / "random.fmu"
    junk.write_bytes(random.Random(7).randbytes(4096).replace(b"PK", b"pk"))
    msg = refused(junk)
    assert "is not a zip archive (4096 bytes starting with" in msg and "expected an FMI 3.0" in msg


def test_zip_without_model_description(tmp_path, real_fmu, no_load_here):
    msg = refused(rewrite(real_fmu, tmp_path / "nomd.fmu", drop=[MD]))
    assert "has no modelDescription.xml at its root; expected an FMI 3.0 Co-Simulation FMU" in msg

    nested = tmp_path / "nested.fmu"  # the FMU's folder zipped instead of its contents
    with zipfile.ZipFile(real_fmu) as zs, zipfile.ZipFile(nested, "w") as zd:
        for item in zs.infolist():
            zd.writestr("three_link_arm/" + item.filename, zs.read(item))
    assert "found three_link_arm/modelDescription.xml: zip the FMU's contents" in refused(nested)


def test_fmi2_model_description(tmp_path, real_fmu, no_load_here):
    bad = rewrite(real_fmu, tmp_path / "fmi2.fmu", md=lambda root: root.set("fmiVersion", "2.0"))
    assert refused(bad) == f"{bad} is an FMI 2.0 FMU; FMI 3.0 Co-Simulation is expected"


# ---- the shared library ----------------------------------------------------------------------------

def test_truncated_shared_library(tmp_path, real_fmu, no_load_here, monkeypatch):
    # Loading one of these in this process died of SIGBUS (cuts inside a segment) or was accepted
    # (cuts after the loaded segments). The static ELF check refuses them before extraction,
    # so neither this process nor the child-process probe ever loads them.
    def no_probe(*args):
        raise AssertionError("a truncated library must be refused before the load probe")

    monkeypatch.setattr(fmu_file, "_probe_load", no_probe)
    with zipfile.ZipFile(real_fmu) as zf:
        size = zf.getinfo(binary_member(zf)).file_size
    for cut in (0, 100, 4096, 8192, size // 2, size - 4096, size - 1):
        bad = rewrite(real_fmu, tmp_path / f"lib{cut}.fmu", binary=lambda b: b[:cut])
        msg = refused(bad)
        assert ".so is " in msg and "expected a complete shared library (rebuild the FMU)" in msg
        assert "truncated" in msg or "not an ELF file" in msg, msg
    monkeypatch.undo()
    with ArmFMU(real_fmu) as arm:  # still alive, and the real one still works
        arm.step((0.01, 0.0, 0.0))


def section_offset(elf: bytes, wanted: str) -> int:
    """File offset of ELF64 section `wanted` (little endian)."""
    shoff, = struct.unpack_from("<Q", elf, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", elf, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", elf, shoff + i * shentsize) for i in range(shnum)]
    strtab = sections[shstrndx][4]
    for s in sections:
        name = elf[strtab + s[0]:elf.index(b"\0", strtab + s[0])].decode()
        if name == wanted:
            return s[4]
    raise LookupError(wanted)


def test_library_that_kills_the_loader_is_probed_in_a_child(tmp_path, real_fmu, no_load_here):
    # A complete ELF whose initialiser is an illegal instruction: dlopen dies of SIGILL.
    def poison(lib: bytes) -> bytes:
        at = section_offset(lib, ".init")
        return lib[:at] + b"\x0f\x0b" + lib[at + 2:]  # ud2

    bad = rewrite(real_fmu, tmp_path / "sigill.fmu", binary=poison)
    msg = refused(bad)
    assert msg.endswith(".so: loading it killed a test process with SIGILL"), msg
    assert "refusing to load binaries/" in msg


def test_load_probe_verdict_is_cached_per_file_version(tmp_path, real_fmu, monkeypatch):
    import os

    copy = tmp_path / "copy.fmu"
    copy.write_bytes(real_fmu.read_bytes())
    calls = []
    probe = fmu_file._probe_load
    monkeypatch.setattr(fmu_file, "_probe_load", lambda lib: calls.append(lib) or probe(lib))
    for _ in range(3):
        with ArmFMU(copy) as arm:
            arm.reset()
    assert len(calls) == 1
    st = copy.stat()
    os.utime(copy, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))  # a new version of the file
    ArmFMU(copy).close()
    assert len(calls) == 2


# ---- the variables ------------------------------------------------------------------------------

def swap_q1_q2(root):
    q1, q2 = variable(root, "q1"), variable(root, "q2")
    vr1, vr2 = q1.get("valueReference"), q2.get("valueReference")
    q1.set("valueReference", vr2)
    q2.set("valueReference", vr1)


def tau2_as_local(root):
    variable(root, "tau2").set("causality", "local")


def m1_as_float32(root):
    variable(root, "m1").tag = "Float32"


def extra_variable_on_qd0_1(root):
    extra = ET.SubElement(root.find("ModelVariables"), "Float64",
                          {"name": "extra", "valueReference": "203", "causality": "local"})
    extra.tail = "\n"


@pytest.mark.parametrize("mutate, expected", [
    (swap_q1_q2, "variable q1: valueReference 11, expected 10"),
    (tau2_as_local, "variable tau2: causality local, expected input"),
    (m1_as_float32, "variable m1: type Float32, expected Float64"),
    (extra_variable_on_qd0_1, "variable extra: valueReference 203, which is qd0_1's"),
])
def test_variables_not_in_the_harness_layout(tmp_path, real_fmu, no_load_here, mutate, expected):
    bad = rewrite(real_fmu, tmp_path / f"{mutate.__name__}.fmu", md=mutate)
    assert refused(bad) == f"{bad} does not have the variable layout of fmus/build.py: {expected}"


def test_layout_is_fmus_build(real_fmu):
    from fmus import build
    from fmpy import read_model_description

    layout = fmu_file.expected_layout()
    assert layout == [(v["name"], v["valueReference"], v["causality"], "Float64") for v in build.variables()]
    md = read_model_description(str(real_fmu))
    assert fmu_file._layout_mismatch(md) is None
