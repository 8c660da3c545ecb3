"""The network FMU, built once per session and unzipped, and its Bus Terminal as an importer
finds it: from terminalsAndIcons.xml and modelDescription.xml, read here with the standard
library only (not with the FMU's build code)."""
from __future__ import annotations

import platform
import shutil
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest

TERMINALS = "terminalsAndIcons/terminalsAndIcons.xml"
MANIFEST = "extra/org.fmi-standard.fmi-ls-bus/fmi-ls-manifest.xml"


@dataclass
class Terminal:
    name: str
    members: dict[str, ET.Element]   # memberName -> the variable's element in modelDescription


@dataclass
class Unzipped:
    fmu: Path
    root: Path
    md: ET.Element
    library: Path
    token: str
    terminals: list[Terminal]
    terminals_xml: Path
    manifest_xml: Path


def _build(work: Path) -> Path:
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("no C compiler on this machine: the network FMU cannot be built")
    from can_bridge.device import bus_fmu

    return bus_fmu.build_bus_fmu(output=work / "arm_bus.fmu", work_dir=work / "build")


def _platform_dir() -> str:
    arch = {"x86_64": "x86_64", "AMD64": "x86_64", "aarch64": "aarch64", "arm64": "aarch64"}
    return f"{arch.get(platform.machine(), platform.machine())}-{platform.system().lower()}"


def read_terminals(root: Path, md: ET.Element) -> list[Terminal]:
    by_name = {v.get("name"): v for v in md.find("ModelVariables")}
    tree = ET.parse(root / TERMINALS).getroot()
    out = []
    for t in tree.iter("Terminal"):
        if t.get("terminalKind") != "org.fmi-ls-bus.network-terminal":
            continue
        members = {}
        for m in t.findall("TerminalMemberVariable"):
            members[m.get("memberName")] = by_name[m.get("variableName")]
        for c in t.findall("Terminal"):
            for m in c.findall("TerminalMemberVariable"):
                members[m.get("memberName")] = by_name[m.get("variableName")]
        out.append(Terminal(t.get("name"), members))
    return out


@pytest.fixture(scope="session")
def bus_fmu_unzipped(tmp_path_factory) -> Unzipped:
    work = tmp_path_factory.mktemp("arm_bus")
    fmu = _build(work)
    root = work / "unzipped"
    with zipfile.ZipFile(fmu) as z:
        z.extractall(root)
    md = ET.parse(root / "modelDescription.xml").getroot()
    cs = md.find("CoSimulation")
    assert cs is not None, "no CoSimulation element"
    lib = root / "binaries" / _platform_dir() / f"{cs.get('modelIdentifier')}.so"
    assert lib.is_file(), f"no binary {lib.relative_to(root)} in the FMU"
    return Unzipped(fmu, root, md, lib, md.get("instantiationToken"), read_terminals(root, md),
                    root / TERMINALS, root / MANIFEST)
