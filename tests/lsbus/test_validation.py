"""The network FMU's files against the published schemas and the LS-BUS text.

Schemas: FMPy ships the FMI 3.0 XSDs (fmpy/schema/fmi3: fmi3ModelDescription.xsd,
fmi3TerminalsAndIcons.xsd, fmi3LayeredStandardManifest.xsd), used from there with lxml
(an FMPy dependency). The LS-BUS manifest's own schema (fmi3LayeredStandardBusManifest.xsd
in modelica/fmi-ls-bus, BSD-2-Clause) is not in FMPy and not vendored here: its element is
declared below from the standard's text, over FMPy's generic manifest schema, and its fixed
values are checked as the LS-BUS document states them.
"""
from __future__ import annotations

import os
import subprocess
import sys
import zipfile

import fmpy
import pytest
from lxml import etree

SCHEMAS = os.path.join(os.path.dirname(fmpy.__file__), "schema", "fmi3")
CAN_MIME = 'application/org.fmi-standard.fmi-ls-bus.can; version="1.0.0"'
LS_BUS_NAME = "org.fmi-standard.fmi-ls-bus"
LS_BUS_DESCRIPTION = ("Layered Standard for the simulation of bus communication on a Physical "
                      "Signal Abstraction or Network Abstraction based level.")


def _validate(xml_path, xsd_path):
    schema = etree.XMLSchema(etree.parse(xsd_path))
    doc = etree.parse(str(xml_path))
    if not schema.validate(doc):
        pytest.fail(f"{xml_path.name} against {os.path.basename(xsd_path)}:\n"
                    + "\n".join(str(e) for e in schema.error_log))
    return doc.getroot()


def test_model_description_validates(bus_fmu_unzipped):
    from fmpy.validation import validate_fmu

    _validate(bus_fmu_unzipped.root / "modelDescription.xml",
              os.path.join(SCHEMAS, "fmi3ModelDescription.xsd"))
    assert validate_fmu(str(bus_fmu_unzipped.fmu)) == []


def test_terminals_and_icons_validates(bus_fmu_unzipped):
    _validate(bus_fmu_unzipped.terminals_xml, os.path.join(SCHEMAS, "fmi3TerminalsAndIcons.xsd"))


def _manifest_schema(tmp_path):
    """The manifest element as LS-BUS 1.0 defines it, over FMPy's generic manifest schema:
    the three fmi-ls attributes required, isBusSimulationFMU an optional boolean."""
    generic = os.path.join(SCHEMAS, "fmi3LayeredStandardManifest.xsd").replace(os.sep, "/")
    xsd = tmp_path / "ls_bus_manifest.xsd"
    xsd.write_text(f"""<?xml version="1.0" encoding="UTF-8"?>
<xs:schema xmlns:xs="http://www.w3.org/2001/XMLSchema"
           xmlns:fmi-ls="http://fmi-standard.org/fmi-ls-manifest">
  <xs:import namespace="http://fmi-standard.org/fmi-ls-manifest" schemaLocation="file://{generic}"/>
  <xs:element name="fmiLayeredStandardManifest">
    <xs:complexType>
      <xs:attribute ref="fmi-ls:fmi-ls-name" use="required"/>
      <xs:attribute ref="fmi-ls:fmi-ls-version" use="required"/>
      <xs:attribute ref="fmi-ls:fmi-ls-description" use="required"/>
      <xs:attribute name="isBusSimulationFMU" type="xs:boolean" default="false"/>
    </xs:complexType>
  </xs:element>
</xs:schema>
""")
    return str(xsd)


def test_ls_bus_manifest_validates(bus_fmu_unzipped, tmp_path):
    root = _validate(bus_fmu_unzipped.manifest_xml, _manifest_schema(tmp_path))
    ns = "{http://fmi-standard.org/fmi-ls-manifest}"
    assert root.get(ns + "fmi-ls-name") == LS_BUS_NAME
    assert root.get(ns + "fmi-ls-version") == "1.0.0"
    assert root.get(ns + "fmi-ls-description") == LS_BUS_DESCRIPTION
    assert root.get("isBusSimulationFMU", "false") in ("false", "0"), "a Network FMU, not a Bus Simulation"


def test_manifest_schema_refuses_a_bad_manifest(tmp_path):
    schema = etree.XMLSchema(etree.parse(_manifest_schema(tmp_path)))
    bad = etree.fromstring(b'<fmiLayeredStandardManifest xmlns:fmi-ls="http://fmi-standard.org/fmi-ls-manifest"'
                           b' fmi-ls:fmi-ls-name="org.fmi-standard.fmi-ls-bus" isBusSimulationFMU="maybe"/>')
    assert not schema.validate(bad)
    assert len(schema.error_log) == 3   # version and description missing, not a boolean


def test_bus_terminal_follows_ls_bus(bus_fmu_unzipped):
    """Network Abstraction, "Variables" and "Bus Terminal": one terminal per network, kind
    and matching rule, four signal members, Rx input triggered Clock, Tx_Data output clocked
    by Tx_Clock, the CAN MIME type; hasEventMode; BusNotifications as a fixed parameter."""
    unz = bus_fmu_unzipped
    assert unz.md.find("CoSimulation").get("hasEventMode") == "true"
    t = etree.parse(str(unz.terminals_xml)).getroot()
    terms = [x for x in t.iter("Terminal") if x.get("terminalKind") == "org.fmi-ls-bus.network-terminal"]
    assert len(terms) == 1
    term = terms[0]
    assert term.get("matchingRule") == "org.fmi-ls-bus.transceiver"
    members = term.findall("TerminalMemberVariable")
    assert sorted(m.get("memberName") for m in members) == ["Rx_Clock", "Rx_Data", "Tx_Clock", "Tx_Data"]
    assert {m.get("variableKind") for m in members} == {"signal"}
    for c in term.findall("Terminal"):
        assert (c.get("name"), c.get("terminalKind"), c.get("matchingRule")) == (
            "Configuration", "org.fmi-ls-bus.network-terminal.configuration", "bus")

    v = unz.terminals[0].members
    rxd, rxc, txd, txc = v["Rx_Data"], v["Rx_Clock"], v["Tx_Data"], v["Tx_Clock"]
    assert (rxd.tag, rxd.get("causality"), rxd.get("mimeType")) == ("Binary", "input", CAN_MIME)
    assert (txd.tag, txd.get("causality"), txd.get("mimeType")) == ("Binary", "output", CAN_MIME)
    assert (rxc.tag, rxc.get("causality"), rxc.get("intervalVariability")) == ("Clock", "input", "triggered")
    assert txc.tag == "Clock"
    if txc.get("causality") == "output":
        assert txc.get("intervalVariability") == "triggered"
    else:
        assert txc.get("causality") == "input" and txc.get("intervalVariability") != "triggered"
    assert rxd.get("clocks") == rxc.get("valueReference")
    assert txd.get("clocks") == txc.get("valueReference")
    if "BusNotifications" in v:
        b = v["BusNotifications"]
        assert (b.tag, b.get("causality"), b.get("variability"), b.get("start")) == (
            "Boolean", "parameter", "fixed", "false")


def _fmutool(*args):
    pytest.importorskip("fmu_manipulation_toolbox")
    code = "import sys; from fmu_manipulation_toolbox.cli.fmutool import fmutool; sys.exit(fmutool())"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)


def test_fmu_manipulation_toolbox_checks_pass(bus_fmu_unzipped):
    """fmu-manipulation-toolbox (Renault's, PyPI): its FMI 3 schema and semantic checks. It
    has no LS-BUS-specific check; -summary lists the bus terminal it recognises."""
    p = _fmutool("-input", str(bus_fmu_unzipped.fmu), "-check")
    assert p.returncode == 0, p.stdout + p.stderr
    p = _fmutool("-input", str(bus_fmu_unzipped.fmu), "-summary")
    assert "org.fmi-ls-bus.network-terminal" in p.stdout + p.stderr


def test_fmu_manipulation_toolbox_check_can_fail(bus_fmu_unzipped, tmp_path):
    """The same check on a copy with one bad attribute fails: the check is not a rubber stamp."""
    bad = tmp_path / "bad.fmu"
    with zipfile.ZipFile(bus_fmu_unzipped.fmu) as src, zipfile.ZipFile(bad, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                data = data.replace(b'causality="independent"', b'causality="bogus"')
            dst.writestr(item, data)
    assert _fmutool("-input", str(bad), "-check").returncode != 0
