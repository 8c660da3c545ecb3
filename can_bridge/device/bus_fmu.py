"""Build the arm as an FMI-LS-BUS 1.0 CAN network FMU (`arm_bus.fmu`, FMI 3.0 Co-Simulation).

    ensure_bus_fmu() -> Path              built first if missing or stale (file-locked)
    build_bus_fmu(force=False) -> Path    the same, or always rebuild

The C sources: can_bridge/device/fmu/ (fmi3_bus.c, lsbus.c, device.c and their headers)
and the arm's physics from plants/fmu/three_link_arm/ (model.c, model.h; not its FMI glue).
Generated at build time, never committed: arm_params.h (fmus.build.c_header, the same
parameters as the first FMU), bus_params.h (this file's lists: value references and
defaults of the device settings), od_tables.h (can_bridge.device.od_c.c_tables, the
object dictionary the EDS files come from).

Besides modelDescription.xml the FMU carries terminalsAndIcons/terminalsAndIcons.xml (one
bus terminal, `org.fmi-ls-bus.network-terminal`, members Rx_Data / Rx_Clock / Tx_Data /
Tx_Clock) and the LS-BUS manifest extra/org.fmi-standard.fmi-ls-bus/fmi-ls-manifest.xml.

Value references: time 0; outputs q1..qd3 10..15, tau_applied1..3 20..22, plant_time 23,
sync_k 24, sync_counter 25, can_status 26, tec 27, dropped_frames 28, drive_error1..3 29..31,
drive_commanded1..3 32..34, drive_injected 35;
the arm's parameters 100 + index (tunable: they take effect at the next
bench reset) and q0_1..qd0_3 200..205 (as in the first FMU); device
settings 300.. (Float64), 320.. (Int32), 340.. (Boolean); input can_fault 400; the fault
injection inputs 410..430 (FAULT_INPUTS); the terminal 1001..1004.

Build, staleness (sha256 of every input, the generated headers included) and validation
follow fmus/build.py and reuse its functions.
"""
from __future__ import annotations

import hashlib
import time
import uuid
import xml.etree.ElementTree as ET
from pathlib import Path

import fmus.build as fb
from can_bridge.wire import codec
from plants.errors import UserError
from plants.params import PARAMETERS, TRUE, X0

HERE = Path(__file__).resolve().parent
SOURCE_DIR = HERE / "fmu"
PHYSICS = ("model.c", "model.h")
BUS_FMU_PATH = fb.FMUS_DIR / "arm_bus.fmu"
MODEL_IDENTIFIER = "arm_bus"
NETWORK = "ArmCAN"          # the terminal's name: the network
MIME = 'application/org.fmi-standard.fmi-ls-bus.can; version="1.0.0"'
LS_NAME = "org.fmi-standard.fmi-ls-bus"
LS_DESCRIPTION = ("Layered Standard for the simulation of bus communication on a Physical Signal "
                  "Abstraction or Network Abstraction based level.")
MANIFEST = f"extra/{LS_NAME}/fmi-ls-manifest.xml"
TERMINALS = "terminalsAndIcons/terminalsAndIcons.xml"

VR_X, VR_TAU, VR_PLANT_TIME = 10, 20, 23
VR_SYNC_K, VR_SYNC_COUNTER, VR_CAN_STATUS, VR_TEC, VR_DROPPED = 24, 25, 26, 27, 28
VR_FLOAT, VR_INT, VR_BOOL = 300, 320, 340
VR_CAN_FAULT = 400
VR_DRIVE_ERROR, VR_DRIVE_CMD, VR_INJECTED, VR_INJ = 29, 32, 35, 410
VR_RX_DATA, VR_RX_CLOCK, VR_TX_DATA, VR_TX_CLOCK = 1001, 1002, 1003, 1004

# device settings (fixed parameters): name, default, unit, description; PlantNode's defaults
FLOATS = (
    ("period", 1e-3, "s", "control period: the physics advances one period per SYNC"),
    ("sync_timeout", 1.0, "s", "SYNC watchdog when 0x1006 = 0 (SYNC not periodic, lockstep)"),
    ("encoder_offset1", 0.0, "rad", "magnet mounting offset of encoder 1"),
    ("encoder_offset2", 0.0, "rad", "magnet mounting offset of encoder 2"),
    ("encoder_offset3", 0.0, "rad", "magnet mounting offset of encoder 3"),
)
INTS = (
    ("sync_loss_cycles", 8, "communication cycles (0x1006) without SYNC -> Fault"),
    ("rpdo_timeout", 10, "SYNCs without a setpoint in Operation enabled -> Fault"),
    ("heartbeat_ms", 200, "producer heartbeat time 0x1017 of every node"),
    ("answer_order", 0, "answer to SYNC: 0 arbitration (by CAN id), 1 encoders-first, 2 interleaved"),
    ("max_torque", codec.TORQUE_LIMIT_PERMILLE, "max torque 0x6072 of every drive [per mille]"),
    ("baudrate", 1000000, "bit/s, announced in a Configuration operation (CAN_BAUDRATE) at power-on; 0: none"),
)
BOOLS = (
    ("truth_stream", False, "bench 0x2002: send Bench_Truth1..3 after the encoder frames"),
    ("setpoint_delayed", False, "bench 0x2003: a setpoint acts one period later (CST), else at once"),
    ("reset_available", True, "bench 0x200A: the bench may reset the arm (0x2000)"),
)
# fault injection inputs (Int32, discrete, settable in Event Mode), acted out at every SYNC
# while set; three each (drive / encoder 1..3), in the order of device.h's DeviceFaults
_INJ = (
    ("drive_fault", "drive {j}: faults at the SYNC (if not in Fault) with this EMCY code, 0x1000..0xFFFF; 0: none"),
    ("drive_fault_silent", "drive {j}: 1: that fault without the EMCY (only the statusword shows it)"),
    ("rogue_enable", "drive {j}: 1: applies and reports rogue_torque{j} whatever it was sent"),
    ("rogue_torque", "drive {j}: the rogue torque [per mille]"),
    ("encoder_status_mask", "encoder {j}: SSI status bits set from encoder_status{j} (0x20 OCF, 0x10 COF, "
                            "0x08 LIN, 0x04 MAG_INC, 0x02 MAG_DEC)"),
    ("encoder_status", "encoder {j}: the values of the bits in encoder_status_mask{j}"),
    ("encoder_parity", "encoder {j}: 1: the SSI word's parity bit is wrong"),
)
FAULT_INPUTS = tuple((f"{n}{j}", VR_INJ + 3 * k + j - 1, d.format(j=j))
                     for k, (n, d) in enumerate(_INJ) for j in (1, 2, 3))
ANSWER_ORDERS = ("arbitration", "encoders-first", "interleaved")
OUTPUTS = (  # name, type, vr, unit, description
    *((n, "Float64", VR_X + j, "rad" if j < 3 else "rad/s", f"true {'angle' if j < 3 else 'velocity'} of "
       f"joint {j % 3 + 1} after the last SYNC") for j, n in enumerate(("q1", "q2", "q3", "qd1", "qd2", "qd3"))),
    *((f"tau_applied{j + 1}", "Float64", VR_TAU + j, "N.m",
       f"torque drive {j + 1} applied over the period that ended at the last SYNC") for j in range(3)),
    ("plant_time", "Float64", VR_PLANT_TIME, "s", "physics time since the last bench reset (sync_k periods)"),
    ("sync_k", "Int32", VR_SYNC_K, None, "SYNCs since the last bench reset (0: the sample-only SYNC)"),
    ("sync_counter", "Int32", VR_SYNC_COUNTER, None, "counter of the last SYNC"),
    ("can_status", "Int32", VR_CAN_STATUS, None, "CAN node state: 1 error active, 2 error passive, 3 bus-off"),
    ("tec", "Int32", VR_TEC, None, "transmit error count, from Bus Error and Confirm operations"),
    ("dropped_frames", "Int32", VR_DROPPED, None, "frames not transmitted while bus-off"),
    *((f"drive_error{j + 1}", "Int32", VR_DRIVE_ERROR + j, None,
       f"drive {j + 1}: its error code 0x603F while in Fault, else 0") for j in range(3)),
    *((f"drive_commanded{j + 1}", "Int32", VR_DRIVE_CMD + j, None,
       f"drive {j + 1}: the torque it was sent at the last SYNC, after its limits [per mille]") for j in range(3)),
    ("drive_injected", "Int32", VR_INJECTED, None,
     "bit j-1: drive j went to Fault by its fault input at the last SYNC"),
)


def expected_layout() -> list[tuple[str, int, str, str]]:
    """(name, valueReference, causality, type) of every variable the harness uses (BusFMU),
    as fmus.fmu_file checks a file before loading it."""
    out = [("time", fb.VR_TIME, "independent", "Float64")]
    out += [(name, vr, "output", kind) for name, kind, vr, _, _ in OUTPUTS]
    out += [(p.name, fb.VR_PARAM + i, "parameter", "Float64") for i, p in enumerate(PARAMETERS)]
    out += [(n, fb.VR_Q0 + j, "parameter", "Float64") for j, n in enumerate(fb.START_NAMES)]
    out += [(n, VR_FLOAT + i, "parameter", "Float64") for i, (n, *_) in enumerate(FLOATS)]
    out += [(n, VR_INT + i, "parameter", "Int32") for i, (n, *_) in enumerate(INTS)]
    out += [(n, VR_BOOL + i, "parameter", "Boolean") for i, (n, *_) in enumerate(BOOLS)]
    out += [("can_fault", VR_CAN_FAULT, "input", "Int32")]
    out += [(n, vr, "input", "Int32") for n, vr, _ in FAULT_INPUTS]
    out += [
            (f"{NETWORK}.Rx_Data", VR_RX_DATA, "input", "Binary"),
            (f"{NETWORK}.Rx_Clock", VR_RX_CLOCK, "input", "Clock"),
            (f"{NETWORK}.Tx_Data", VR_TX_DATA, "output", "Binary"),
            (f"{NETWORK}.Tx_Clock", VR_TX_CLOCK, "output", "Clock")]
    return out


def checked(path: Path):
    """The network FMU at `path`, checked before anything of it is loaded (fmus.fmu_file):
    a complete archive, FMI 3.0 Co-Simulation, this file's variable layout, a complete
    binary; anything else is a one-line UserError."""
    from fmus.fmu_file import checked_fmu
    fmu = checked_fmu(Path(path), expected_layout, kind="the arm's network FMU (arm_bus) of this project",
                      source="can_bridge/device/bus_fmu.py", internal_step=False)
    if fmu.md.coSimulation.modelIdentifier != MODEL_IDENTIFIER:
        raise UserError(f"bus FMU {path}: model identifier {fmu.md.coSimulation.modelIdentifier!r}, "
                        f"expected {MODEL_IDENTIFIER!r}")
    return fmu


# ---- the generated header --------------------------------------------------------------

def bus_header() -> str:
    def c_bool(v):
        return "1" if v else "0"

    lines = [
        "/* Generated by can_bridge/device/bus_fmu.py: do not edit, do not commit. */",
        "#ifndef ARM_BUS_PARAMS_H", "#define ARM_BUS_PARAMS_H", "",
        "#include <stdint.h>", "",
        f"#define BUS_VR_TIME {fb.VR_TIME}", f"#define BUS_VR_X {VR_X}", f"#define BUS_VR_TAU {VR_TAU}",
        f"#define BUS_VR_PLANT_TIME {VR_PLANT_TIME}", f"#define BUS_VR_SYNC_K {VR_SYNC_K}",
        f"#define BUS_VR_SYNC_COUNTER {VR_SYNC_COUNTER}", f"#define BUS_VR_CAN_STATUS {VR_CAN_STATUS}",
        f"#define BUS_VR_TEC {VR_TEC}", f"#define BUS_VR_DROPPED {VR_DROPPED}",
        f"#define BUS_VR_FLOAT {VR_FLOAT}", f"#define BUS_VR_INT {VR_INT}", f"#define BUS_VR_BOOL {VR_BOOL}",
        f"#define BUS_VR_CAN_FAULT {VR_CAN_FAULT}", f"#define BUS_VR_INJ {VR_INJ}",
        f"#define BUS_VR_DRIVE_ERROR {VR_DRIVE_ERROR}", f"#define BUS_VR_DRIVE_CMD {VR_DRIVE_CMD}",
        f"#define BUS_VR_INJECTED {VR_INJECTED}",
        f"#define BUS_VR_RX_DATA {VR_RX_DATA}", f"#define BUS_VR_RX_CLOCK {VR_RX_CLOCK}",
        f"#define BUS_VR_TX_DATA {VR_TX_DATA}", f"#define BUS_VR_TX_CLOCK {VR_TX_CLOCK}",
        f"#define BUS_SYNC_ID 0x{codec.SYNC_ID:03X}", f"#define BUS_BENCH_NODE 0x{codec.BENCH_NODE:02X}",
        f"#define BUS_SYNC_COUNTER_MAX {codec.SYNC_COUNTER_MAX}", "",
        "enum {", *[f"    BUS_F_{n} = {i}," for i, (n, *_) in enumerate(FLOATS)], f"    BUS_N_FLOAT = {len(FLOATS)}", "};",
        "enum {", *[f"    BUS_I_{n} = {i}," for i, (n, *_) in enumerate(INTS)], f"    BUS_N_INT = {len(INTS)}", "};",
        "enum {", *[f"    BUS_B_{n} = {i}," for i, (n, *_) in enumerate(BOOLS)], f"    BUS_N_BOOL = {len(BOOLS)}", "};",
        "static const double bus_float_default[BUS_N_FLOAT] = {"
        + ", ".join(fb._num(v) for _, v, *_ in FLOATS) + "};",
        "static const int32_t bus_int_default[BUS_N_INT] = {" + ", ".join(str(v) for _, v, _ in INTS) + "};",
        "static const int32_t bus_bool_default[BUS_N_BOOL] = {" + ", ".join(c_bool(v) for _, v, _ in BOOLS) + "};",
        "", "#endif", "",
    ]
    return "\n".join(lines)


def od_header() -> str:
    try:
        from can_bridge.device import od_c
    except ImportError as exc:
        raise UserError(f"cannot build the bus FMU: can_bridge/device/od_c.py is missing ({exc})") from None
    return od_c.c_tables()


# ---- XML ---------------------------------------------------------------------------------

def _var(mv, kind: str, **attrs) -> ET.Element:
    return ET.SubElement(mv, kind, {k: str(v) for k, v in attrs.items() if v is not None})


def model_description_xml(token: str) -> str:
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "3.0", "modelName": MODEL_IDENTIFIER,
        "description": "Planar three-link arm with three CiA 402 drives and three AS5045 encoder "
                       "boards behind an FMI-LS-BUS 1.0 CAN network terminal (hil-oc; docs/ls-bus.md)",
        "generationTool": "hil-oc can_bridge/device/bus_fmu.py", "instantiationToken": token,
        "variableNamingConvention": "structured",
    })
    ET.SubElement(root, "CoSimulation", {
        "modelIdentifier": MODEL_IDENTIFIER, "canHandleVariableCommunicationStepSize": "true",
        "hasEventMode": "true", "canGetAndSetFMUState": "false", "canSerializeFMUState": "false",
    })
    var_units = {v["unit"] for v in fb.variables()} | {u for *_, u, _ in OUTPUTS if u} | {"s", "rad"}
    units = ET.SubElement(root, "UnitDefinitions")
    for name in sorted(var_units):
        ET.SubElement(ET.SubElement(units, "Unit", {"name": name}), "BaseUnit",
                      {k: str(e) for k, e in fb.BASE_UNITS[name].items()})
    cats = ET.SubElement(root, "LogCategories")
    ET.SubElement(cats, "Category", {"name": "logStatusError", "description": "refused calls and why"})
    ET.SubElement(cats, "Category", {"name": "logStatusWarning", "description": "warnings"})
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0", "stopTime": "1", "stepSize": "0.001"})
    mv = ET.SubElement(root, "ModelVariables")
    _var(mv, "Float64", name="time", valueReference=fb.VR_TIME, causality="independent",
         variability="continuous", unit="s", description="simulation time")
    for name, kind, vr, unit, desc in OUTPUTS:
        _var(mv, kind, name=name, valueReference=vr, description=desc, causality="output",
             variability="discrete", initial="calculated", unit=unit)
    defaults = TRUE.as_dict()
    for i, p in enumerate(PARAMETERS):
        _var(mv, "Float64", name=p.name, valueReference=fb.VR_PARAM + i,
             description=p.description + " (tunable in Event Mode: from the next bench reset on)",
             causality="parameter", variability="tunable", initial="exact", unit=p.unit, start=fb._num(defaults[p.name]))
    for j, name in enumerate(fb.START_NAMES):
        _var(mv, "Float64", name=name, valueReference=fb.VR_Q0 + j, causality="parameter", variability="fixed",
             description=f"bench x0 (0x2001): start {'angle' if j < 3 else 'angular velocity'} of joint {j % 3 + 1}",
             initial="exact", unit="rad" if j < 3 else "rad/s", start=fb._num(X0[j]))
    for i, (name, v, unit, desc) in enumerate(FLOATS):
        _var(mv, "Float64", name=name, valueReference=VR_FLOAT + i, description=desc, causality="parameter",
             variability="fixed", initial="exact", unit=unit, start=fb._num(v))
    for i, (name, v, desc) in enumerate(INTS):
        _var(mv, "Int32", name=name, valueReference=VR_INT + i, description=desc, causality="parameter",
             variability="fixed", initial="exact", start=v)
    for i, (name, v, desc) in enumerate(BOOLS):
        _var(mv, "Boolean", name=name, valueReference=VR_BOOL + i, description=desc, causality="parameter",
             variability="fixed", initial="exact", start="true" if v else "false")
    _var(mv, "Int32", name="can_fault", valueReference=VR_CAN_FAULT, causality="input", variability="discrete",
         start=0, description="bus fault: 0 none, 1 error passive, 2 bus-off (Status operations; "
                              "nothing is sent while bus-off)")
    for name, vr, desc in FAULT_INPUTS:
        _var(mv, "Int32", name=name, valueReference=vr, causality="input", variability="discrete",
             start=0, description=desc)
    rx = _var(mv, "Binary", name=f"{NETWORK}.Rx_Data", valueReference=VR_RX_DATA, causality="input",
              variability="discrete", mimeType=MIME, clocks=VR_RX_CLOCK,
              description="bus operations to the devices")
    ET.SubElement(rx, "Start", {"value": ""})   # an input needs a start value: no operations
    _var(mv, "Clock", name=f"{NETWORK}.Rx_Clock", valueReference=VR_RX_CLOCK, causality="input",
         variability="discrete", intervalVariability="triggered", description="Rx_Data holds operations")
    _var(mv, "Binary", name=f"{NETWORK}.Tx_Data", valueReference=VR_TX_DATA, causality="output",
         variability="discrete", initial="calculated", mimeType=MIME, clocks=VR_TX_CLOCK,
         description="bus operations from the devices")
    _var(mv, "Clock", name=f"{NETWORK}.Tx_Clock", valueReference=VR_TX_CLOCK, causality="output",
         variability="discrete", intervalVariability="triggered", description="Tx_Data holds operations")
    ms = ET.SubElement(root, "ModelStructure")
    outs = [vr for _, _, vr, _, _ in OUTPUTS] + [VR_TX_DATA, VR_TX_CLOCK]
    for vr in outs:
        ET.SubElement(ms, "Output", {"valueReference": str(vr)})
    for vr in [vr for _, _, vr, _, _ in OUTPUTS] + [VR_TX_CLOCK]:   # clocked Tx_Data is not one
        ET.SubElement(ms, "InitialUnknown", {"valueReference": str(vr)})
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def terminals_xml() -> str:
    root = ET.Element("fmiTerminalsAndIcons", {"fmiVersion": "3.0"})
    ts = ET.SubElement(root, "Terminals")
    t = ET.SubElement(ts, "Terminal", {"terminalKind": "org.fmi-ls-bus.network-terminal", "name": NETWORK,
                                       "matchingRule": "org.fmi-ls-bus.transceiver",
                                       "description": "the arm's CAN: drives 1-3, encoders 0x11-0x13, bench 0x20"})
    for member in ("Rx_Data", "Rx_Clock", "Tx_Data", "Tx_Clock"):
        ET.SubElement(t, "TerminalMemberVariable", {"variableName": f"{NETWORK}.{member}",
                                                    "memberName": member, "variableKind": "signal"})
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def manifest_xml() -> str:
    ns = "http://fmi-standard.org/fmi-ls-manifest"
    ET.register_namespace("fmi-ls", ns)
    root = ET.Element("fmiLayeredStandardManifest", {
        f"{{{ns}}}fmi-ls-name": LS_NAME, f"{{{ns}}}fmi-ls-version": "1.0.0",
        f"{{{ns}}}fmi-ls-description": LS_DESCRIPTION, "isBusSimulationFMU": "false"})
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def build_description_xml(c_files: list[str]) -> str:
    return fb.build_description_xml(c_files).replace(
        f'modelIdentifier="{fb.MODEL_IDENTIFIER}"', f'modelIdentifier="{MODEL_IDENTIFIER}"')


# ---- checks beyond FMPy's --------------------------------------------------------------------

def check_extras(unzipdir: Path) -> list[str]:
    """The terminal and the manifest: FMPy's FMI 3 schemas where it has them, the LS-BUS rules
    by hand (its manifest schema imports the FMI one from the web)."""
    from lxml import etree
    import fmpy

    problems: list[str] = []
    schema_dir = Path(fmpy.__file__).parent / "schema" / "fmi3"
    doc = etree.parse(str(unzipdir / TERMINALS))
    schema = etree.XMLSchema(etree.parse(str(schema_dir / "fmi3TerminalsAndIcons.xsd")))
    if not schema.validate(doc):
        problems += [f"{TERMINALS}: {e.message}" for e in schema.error_log]
    md = ET.parse(unzipdir / "modelDescription.xml").getroot()
    variables = {v.get("name"): v for v in md.find("ModelVariables")}
    terms = doc.getroot().findall("Terminals/Terminal")
    if len(terms) != 1 or terms[0].get("terminalKind") != "org.fmi-ls-bus.network-terminal" \
            or terms[0].get("matchingRule") != "org.fmi-ls-bus.transceiver":
        problems.append(f"{TERMINALS}: expected one org.fmi-ls-bus.network-terminal (transceiver)")
    for t in terms:
        members = {m.get("memberName"): m.get("variableName") for m in t.findall("TerminalMemberVariable")}
        if set(members) != {"Rx_Data", "Rx_Clock", "Tx_Data", "Tx_Clock"}:
            problems.append(f"{TERMINALS}: members {sorted(members)}")
        for member, name in members.items():
            v = variables.get(name)
            want = ("Binary" if member.endswith("Data") else "Clock",
                    "input" if member.startswith("Rx") else "output")
            if v is None or (v.tag, v.get("causality")) != want:
                problems.append(f"{TERMINALS}: {member} -> {name}: not a {want[1]} {want[0]} variable")
            elif v.tag == "Binary" and v.get("mimeType") != MIME:
                problems.append(f"{name}: mimeType {v.get('mimeType')!r}")
    man = etree.parse(str(unzipdir / MANIFEST)).getroot()
    ns = "{http://fmi-standard.org/fmi-ls-manifest}"
    want = {f"{ns}fmi-ls-name": LS_NAME, f"{ns}fmi-ls-version": "1.0.0", f"{ns}fmi-ls-description": LS_DESCRIPTION}
    for k, v in want.items():
        if man.get(k) != v:
            problems.append(f"{MANIFEST}: {k.replace(ns, 'fmi-ls:')} = {man.get(k)!r}, expected {v!r}")
    if man.tag != "fmiLayeredStandardManifest" or man.get("isBusSimulationFMU") not in ("false", None):
        problems.append(f"{MANIFEST}: not a network FMU's manifest")
    return problems


# ---- building ------------------------------------------------------------------------------

def _sources() -> list[Path]:
    files = [p for p in sorted(SOURCE_DIR.iterdir()) if p.is_file() and not p.name.startswith(".")
             and p.suffix in (".c", ".h", ".inc")]
    if not (SOURCE_DIR / "device.c").is_file():
        raise UserError(f"cannot build the bus FMU: {SOURCE_DIR / 'device.c'} does not exist yet")
    return files + [fb.SOURCE_DIR / n for n in PHYSICS]


def _generated() -> dict[str, str]:
    return {"bus_params.h": bus_header(), "od_tables.h": od_header()}


def inputs_hash(generated: dict[str, str] | None = None) -> str:
    import fmpy

    generated = _generated() if generated is None else generated
    h = hashlib.sha256()
    items = [(f"sources/{p.name}", p.read_bytes()) for p in _sources()]
    items += [(f"generated/{n}", t.encode()) for n, t in sorted(generated.items())]
    items += [("plants/params.py", Path(fb.params_module.__file__).read_bytes()),
              ("fmus/build.py", Path(fb.__file__).read_bytes()),
              ("can_bridge/device/bus_fmu.py", Path(__file__).read_bytes()),
              ("fmpy", fmpy.__version__.encode())]
    for name, data in items:
        h.update(name.encode() + b"\0" + len(data).to_bytes(8, "little") + data)
    return h.hexdigest()


def _build(output: Path, work_dir: Path, digest: str, generated: dict[str, str]) -> None:
    token = "{" + str(uuid.UUID(hex=digest[:32])) + "}"
    files = _sources()
    fb.assemble(output, work_dir, digest, files, generated={"arm_params.h": fb.c_header(token), **generated},
                build_description=build_description_xml([p.name for p in files if p.suffix == ".c"]),
                model_description=model_description_xml(token), model_identifier=MODEL_IDENTIFIER,
                what="bus FMU", members={TERMINALS: terminals_xml(), MANIFEST: manifest_xml()},
                check=check_extras)


def build_bus_fmu_report(force: bool = False, *, output: Path | None = None,
                         work_dir: Path | None = None) -> tuple[Path, float | None]:
    """The bus FMU's path and its build time in seconds (None: it was up to date)."""
    output = Path(output).resolve() if output else BUS_FMU_PATH
    if work_dir is None:   # under the first FMU's (git-ignored) build directory
        work_dir = fb.BUILD_DIR / "arm_bus" if output == BUS_FMU_PATH else output.parent / f".{output.stem}.build"
    work_dir = Path(work_dir)
    generated = _generated()
    if not force and output.is_file() and fb.stored_hash(output) == inputs_hash(generated):
        return output, None
    with fb._file_lock(work_dir / "build.lock"):
        digest = inputs_hash(generated)
        if not force and output.is_file() and fb.stored_hash(output) == digest:
            return output, None
        t0 = time.perf_counter()
        _build(output, work_dir, digest, generated)
        return output, time.perf_counter() - t0


def build_bus_fmu(force: bool = False, *, output: Path | None = None, work_dir: Path | None = None) -> Path:
    return build_bus_fmu_report(force, output=output, work_dir=work_dir)[0]


def ensure_bus_fmu(*, output: Path | None = None, work_dir: Path | None = None) -> Path:
    return build_bus_fmu(False, output=output, work_dir=work_dir)
