"""Building the FMU: from clean, validation, staleness, rebuilds, compile errors, concurrency.

Each build goes into a temporary folder from a copy of the C sources (about 1 s each).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile

import pytest
from fmpy.validation import validate_fmu

from fmus import build
from fmus.runtime import ArmFMU
from plants.errors import UserError


@pytest.fixture
def sources(tmp_path):
    dst = tmp_path / "src"
    shutil.copytree(build.SOURCE_DIR, dst, ignore=shutil.ignore_patterns(".*"))
    return dst


def test_clean_build_passes_fmpy_validation(tmp_path, sources):
    out = tmp_path / "three_link_arm.fmu"
    path, seconds = build.build_fmu_report(force=True, sources=sources, output=out)
    assert path == out and seconds is not None
    assert validate_fmu(str(out)) == []
    with zipfile.ZipFile(out) as zf:
        names = set(zf.namelist())
    assert {"modelDescription.xml", "sources/buildDescription.xml", "sources/model.c",
            "sources/arm_params.h", build.HASH_MEMBER} <= names
    assert any(n.startswith("binaries/x86_64-linux/") for n in names)
    assert build.stored_hash(out) == build.inputs_hash(sources)
    log = (tmp_path / ".three_link_arm.build" / "build.log").read_text()
    assert "warning:" not in log  # built with -Wall -Wextra -Wpedantic
    with ArmFMU(out) as arm:  # and it runs
        arm.step((0.1, 0.0, 0.0))


def test_hash_follows_every_input(sources):
    h0 = build.inputs_hash(sources)
    model_c = sources / "model.c"
    text = model_c.read_text()
    model_c.write_text(text + "\n/* a comment */\n")
    assert build.inputs_hash(sources) != h0
    model_c.write_text(text)
    assert build.inputs_hash(sources) == h0
    (sources / "extra.h").write_text("/* new file */\n")
    assert build.inputs_hash(sources) != h0


def test_rebuilt_when_sources_change_and_only_then(tmp_path, sources):
    out = tmp_path / "arm.fmu"
    assert build.is_stale(out, sources)  # missing
    _, first = build.build_fmu_report(sources=sources, output=out)
    assert first is not None
    mtime = out.stat().st_mtime_ns
    assert build.ensure_fmu(sources=sources, output=out) == out
    assert out.stat().st_mtime_ns == mtime  # up to date: not rebuilt
    assert build.build_fmu_report(sources=sources, output=out)[1] is None

    (sources / "model.c").write_text((sources / "model.c").read_text() + "\n/* changed */\n")
    assert build.is_stale(out, sources)
    _, again = build.build_fmu_report(sources=sources, output=out)
    assert again is not None and not build.is_stale(out, sources)
    with zipfile.ZipFile(out) as zf:
        assert b"/* changed */" in zf.read("sources/model.c")

    out.write_bytes(out.read_bytes()[:1000])  # a damaged product counts as stale
    assert build.is_stale(out, sources)
    build.ensure_fmu(sources=sources, output=out)
    assert validate_fmu(str(out)) == []


def test_compile_error_is_one_line_user_error(tmp_path, sources):
    (sources / "model.c").write_text("#error deliberately broken\n" + (sources / "model.c").read_text())
    out = tmp_path / "broken.fmu"
    with pytest.raises(UserError) as exc:
        build.build_fmu(force=True, sources=sources, output=out)
    msg = str(exc.value)
    assert "\n" not in msg and "deliberately broken" in msg and "build.log" in msg
    log = msg.rsplit("full log: ", 1)[1].rstrip(")")
    assert os.path.isfile(log)
    assert not out.exists()  # nothing half-built left behind


def test_two_processes_build_once(tmp_path, sources):
    out = tmp_path / "shared.fmu"
    code = ("import sys; from fmus.build import build_fmu_report; "
            "print(build_fmu_report(sources=sys.argv[1], output=sys.argv[2])[1])")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(sources), str(out)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), results
    printed = sorted(r[0].strip() for r in results)
    assert printed[1] == "None" and printed[0] != "None"  # one built, the other waited and reused it
    assert validate_fmu(str(out)) == []


def test_generated_header_and_description_come_from_params():
    from plants.params import PARAMETERS, TRUE

    header = build.c_header("{token}")
    xml = build.model_description_xml("{token}")
    for i, p in enumerate(PARAMETERS):
        assert f"ARM_P_{p.name} = {i}," in header
        assert f"{TRUE.as_dict()[p.name]!r}, /* {p.name} */" in header
        assert f'name="{p.name}" valueReference="{100 + i}"' in xml
    assert "ARM_INTERNAL_STEP 0.0001" in header and 'fixedInternalStepSize="0.0001"' in xml
