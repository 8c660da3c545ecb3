"""Symbol hygiene of the FMU binary: it exports exactly the FMI 3.0 API, so several FMUs
(which may share internal names such as arm_rk4) load side by side in one process.
Truth: `nm -D` on the binary, against the functions the standard header fmi3Functions.h
(shipped by FMPy) declares.
"""
from __future__ import annotations

import ctypes
import re
import shutil
import subprocess
import zipfile
from pathlib import Path

import fmpy
import pytest

from fmus.build import MODEL_IDENTIFIER, ensure_fmu

pytestmark = pytest.mark.skipif(shutil.which("nm") is None, reason="nm (binutils) not installed")


@pytest.fixture(scope="module")
def binary(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fmu-bin")
    member = f"binaries/x86_64-linux/{MODEL_IDENTIFIER}.so"
    with zipfile.ZipFile(ensure_fmu()) as zf:
        zf.extract(member, out)
    return out / member


def exported(path: Path) -> set[str]:
    text = subprocess.run(["nm", "-D", "--defined-only", str(path)], check=True,
                          capture_output=True, text=True).stdout
    return {line.split()[-1] for line in text.splitlines() if line.strip()}


def fmi3_api() -> set[str]:
    header = Path(fmpy.__file__).parent / "c-code" / "fmi3Functions.h"
    return set(re.findall(r"^FMI3_Export\s+\w+TYPE\s+(fmi3\w+);", header.read_text(), re.M))


def test_only_the_fmi3_functions_are_exported(binary):
    api = fmi3_api()
    assert len(api) > 50          # the header parsed
    names = exported(binary)
    assert names - api == set(), "internal symbols exported"
    assert api - names == set(), "FMI 3.0 functions missing"


def test_internal_functions_cannot_be_bound_from_outside(binary):
    lib = ctypes.CDLL(str(binary), mode=ctypes.RTLD_GLOBAL)
    assert lib.fmi3GetVersion is not None
    for name in ("arm_lump", "arm_rk4", "arm_derivatives", "arm_check_params", "arm_outputs"):
        with pytest.raises(AttributeError):
            getattr(lib, name)
