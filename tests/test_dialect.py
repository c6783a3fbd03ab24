"""The Skein dialect: XML <-> committed generated module <-> C bindings <-> wire, plus the mavutil helper."""

from __future__ import annotations

import importlib.util
import os
import shutil
import socket
import struct
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from pymavlink.generator import mavparse
from pymavlink.generator.mavcrc import x25crc

import mavlink_dialect
from mavlink_dialect import DIALECT_XML, mavlink
from mavlink_dialect.generate import GENERATED_PY, generate_c, generate_python

# The message definitions as specified (name, type, array length), in declaration order. Written out
# independently of the XML so that a wrong XML, not just a stale generated file, fails the tests.
SPEC: dict[str, tuple[int, list[tuple[str, str, int]]]] = {
    "THRUST_TORQUE_TARGET": (
        53000,
        [
            ("time_usec", "uint64_t", 0),
            ("target_system", "uint8_t", 0),
            ("target_component", "uint8_t", 0),
            ("thrust", "float", 0),
            ("torque", "float", 3),
        ],
    ),
    "SKEIN_GROUND_TRUTH": (
        53001,
        [
            ("time_usec", "uint64_t", 0),
            ("wind_ned", "float", 3),
            ("force_aero_ned", "float", 3),
            ("torque_aero_frd", "float", 3),
            ("rotor_speed", "float", 4),
            ("accel_ned", "float", 3),
            ("euler_accel", "float", 3),
            ("thrust_applied", "float", 0),
            ("torque_applied_frd", "float", 3),
            ("saturated_rotors", "uint8_t", 0),
            ("on_ground", "uint8_t", 0),
        ],
    ),
    "SKEIN_LINK_STATS": (
        53002,
        [("time_usec", "uint64_t", 0)]
        + [
            (name, "uint32_t", 0)
            for name in (
                "rx_frames",
                "bad_frames",
                "wrong_target",
                "bad_values",
                "saturated_commands",
                "refused_commands",
                "unknown_messages",
            )
        ],
    ),
}
# MAVLink 2 extension fields (after <extensions/>), in declaration order: on the wire after the sorted
# fields, unsorted, and not part of CRC_EXTRA, so older receivers still parse the message.
EXTENSIONS: dict[str, list[tuple[str, str, int]]] = {
    "SKEIN_LINK_STATS": [
        (name, "uint32_t", 0) for name in ("unsigned_frames", "bad_signatures", "replayed_frames", "injected_losses")
    ],
}


def _all_fields(name: str) -> list[tuple[str, str, int]]:
    return SPEC[name][1] + EXTENSIONS.get(name, [])

_TYPE_SIZE = {"uint64_t": 8, "float": 4, "uint32_t": 4, "uint8_t": 1}

# Dyadic values: exact in float32, so C, Python and the wire agree bit for bit.
SAMPLES: dict[str, dict[str, Any]] = {
    "THRUST_TORQUE_TARGET": {
        "time_usec": 1_234_567_890_123,
        "target_system": 3,
        "target_component": 1,
        "thrust": 12.5,
        "torque": [0.25, -0.125, 1.5],
    },
    "SKEIN_GROUND_TRUTH": {
        "time_usec": 2**40 + 7,
        "wind_ned": [3.5, -1.25, 0.5],
        "force_aero_ned": [-0.75, 0.375, 2.0],
        "torque_aero_frd": [0.0625, -0.03125, 0.5],
        "rotor_speed": [400.0, 410.5, 399.25, 420.75],
        "accel_ned": [0.5, -0.25, -9.75],
        "euler_accel": [1.0, -2.0, 0.125],
        "thrust_applied": 14.25,
        "torque_applied_frd": [0.5, -0.5, 0.0],
        "saturated_rotors": 0b1010,
        "on_ground": 1,
    },
    "SKEIN_LINK_STATS": {
        "time_usec": 60_000_000,
        "rx_frames": 4_000_000_000,
        "bad_frames": 17,
        "wrong_target": 3,
        "bad_values": 2,
        "saturated_commands": 123_456,
        "refused_commands": 9,
        "unknown_messages": 1,
        "unsigned_frames": 5,
        "bad_signatures": 4_000_000_001,
        "replayed_frames": 6,
        "injected_losses": 65_536,
    },
}


def _msg_class(module: ModuleType, name: str) -> Any:
    return getattr(module, f"MAVLink_{name.lower()}_message")


def _load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _wire_order(fields: list[tuple[str, str, int]]) -> list[tuple[str, str, int]]:
    """MAVLink 2 wire order of the non-extension fields: stable sort by element size, largest first."""
    return sorted(fields, key=lambda f: -_TYPE_SIZE[f[1]])


def _expected_crc_extra(name: str, fields: list[tuple[str, str, int]]) -> int:
    """CRC_EXTRA per the MAVLink spec: over the name and the fields in wire order."""
    crc = x25crc()
    crc.accumulate_str(name + " ")
    for fname, ftype, alen in _wire_order(fields):
        crc.accumulate_str(ftype + " ")
        crc.accumulate_str(fname + " ")
        if alen:
            crc.accumulate([alen])
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("py") / "skein.py"  # the name sets the module's DIALECT constant
    generate_python(out)
    return out


def test_committed_module_is_exactly_mavgen_output(regenerated: Path) -> None:
    # mavgen's Python output is deterministic (no dates, only include basenames), so compare every byte.
    assert regenerated.read_bytes() == GENERATED_PY.read_bytes(), (
        "mavlink_dialect/generated/skein.py is stale or hand-edited: run python -m mavlink_dialect.generate"
    )


def test_package_exports_the_committed_module() -> None:
    assert Path(mavlink.__file__).resolve() == GENERATED_PY
    assert mavlink_dialect.DIALECT_XML == DIALECT_XML and DIALECT_XML.is_file()
    assert mavlink.WIRE_PROTOCOL_VERSION == "2.0"
    assert mavlink.DIALECT == "skein"


@pytest.fixture(scope="module")
def fresh(regenerated: Path) -> ModuleType:
    """The freshly generated module, imported once for the module's tests."""
    return _load(regenerated, "skein_regenerated")


@pytest.mark.parametrize("name", sorted(SPEC))
def test_message_definitions(fresh: ModuleType, name: str) -> None:
    msg_id, fields = SPEC[name]
    for module in (mavlink, fresh):
        cls = _msg_class(module, name)
        assert cls.id == msg_id == getattr(module, f"MAVLINK_MSG_ID_{name}")
        assert cls.msgname == name
        ext = EXTENSIONS.get(name, [])
        assert cls.fieldnames == [f[0] for f in fields + ext]
        assert cls.fieldtypes == [f[1] for f in fields + ext]
        # mavgen lists array_lengths in wire order (ordered_fieldnames), unlike fieldnames/fieldtypes.
        assert cls.ordered_fieldnames == [f[0] for f in _wire_order(fields) + ext]
        assert cls.array_lengths == [f[2] for f in _wire_order(fields) + ext]
        assert cls.crc_extra == _expected_crc_extra(name, fields)
        assert module.mavlink_map[msg_id] is cls
    committed, new = _msg_class(mavlink, name), _msg_class(fresh, name)
    for attr in ("fieldunits_by_name", "orders", "lengths"):
        assert getattr(committed, attr) == getattr(new, attr), attr
    assert committed.unpacker.format == new.unpacker.format


def test_message_ids_are_private() -> None:
    assert all(53000 <= msg_id < 53100 for msg_id, _ in SPEC.values())
    ours = {cls.id for cls in mavlink.mavlink_map.values() if cls.msgname in SPEC}
    assert ours == {msg_id for msg_id, _ in SPEC.values()}


def test_commands() -> None:
    assert mavlink.MAV_CMD_SKEIN_SIM_RESET == 53000
    assert mavlink.MAV_CMD_SKEIN_FAILSAFE_CLEAR == 53001
    mav_cmd = mavlink.enums["MAV_CMD"]
    assert mav_cmd[53000].name == "MAV_CMD_SKEIN_SIM_RESET"
    assert "-1" in mav_cmd[53000].param[1]
    assert mav_cmd[53001].name == "MAV_CMD_SKEIN_FAILSAFE_CLEAR"
    # The extension must merge into common's MAV_CMD, not replace it.
    assert mavlink.MAV_CMD_COMPONENT_ARM_DISARM == 400 and 400 in mav_cmd


def test_everything_is_documented() -> None:
    # mavgen reads a field's description from its text (a nested <description> would be dropped silently).
    xml = mavparse.MAVXML(str(DIALECT_XML), mavparse.PROTOCOL_2_0)
    assert {m.name for m in xml.message} == set(SPEC)
    for m in xml.message:
        assert m.description.strip(), m.name
        for f in m.fields:
            assert f.description.strip(), f"{m.name}.{f.name}"
    root = ET.parse(DIALECT_XML).getroot()
    units = {
        (m.get("name"), f.get("name")): f.get("units") for m in root.iter("message") for f in m.iter("field")
    }
    assert units[("THRUST_TORQUE_TARGET", "thrust")] == "N"
    assert units[("THRUST_TORQUE_TARGET", "torque")] == "N.m"
    assert units[("SKEIN_GROUND_TRUTH", "wind_ned")] == "m/s"
    assert units[("SKEIN_GROUND_TRUTH", "euler_accel")] == "rad/s/s"
    assert all(units[(name, "time_usec")] == "us" for name in SPEC)


def test_vendored_xml_is_untouched_pymavlink_copy() -> None:
    import pymavlink

    upstream = Path(pymavlink.__file__).parent / "dialects" / "v20"
    for name in ("common.xml", "standard.xml", "minimal.xml"):
        assert (DIALECT_XML.parent / name).read_bytes() == (upstream / name).read_bytes(), name


def test_validation_is_on(tmp_path: Path) -> None:
    # A message without <description> violates mavschema.xsd; generation must refuse it.
    for name in ("common.xml", "standard.xml", "minimal.xml"):
        shutil.copy(DIALECT_XML.parent / name, tmp_path / name)
    text = DIALECT_XML.read_text()
    start = text.index("<description>Ground to vehicle")
    broken = text[:start] + text[text.index("</description>", start) + len("</description>") :]
    (tmp_path / "skein.xml").write_text(broken)
    with pytest.raises(RuntimeError, match="mavgen failed"):
        generate_python(tmp_path / "out" / "skein.py", xml=tmp_path / "skein.xml")


def _parse_all(data: bytes, byte_by_byte: bool = False) -> list[Any]:
    parser = mavlink.MAVLink(None)
    if byte_by_byte:
        msgs = [m for b in data if (m := parser.parse_char(bytes([b]))) is not None]
    else:
        msgs = parser.parse_buffer(data) or []
    assert parser.total_receive_errors == 0
    return msgs


def _random_fields(name: str, rng: np.random.Generator) -> dict[str, Any]:
    fields = _all_fields(name)
    out: dict[str, Any] = {}
    for fname, ftype, alen in fields:
        if ftype == "float":
            vals = [float(x) for x in rng.uniform(-1e3, 1e3, max(alen, 1))]
            out[fname] = vals if alen else vals[0]
        else:
            hi = 2 ** (8 * _TYPE_SIZE[ftype])
            out[fname] = int(rng.integers(0, hi, dtype=np.uint64)) if hi > 2**63 else int(rng.integers(0, hi))
    return out


def _assert_fields(msg: Any, expected: dict[str, Any]) -> None:
    for fname, value in expected.items():
        got = getattr(msg, fname)
        if isinstance(value, list):
            assert list(got) == [float(np.float32(v)) for v in value], fname
        elif isinstance(value, float):
            assert got == float(np.float32(value)), fname
        else:
            assert got == value, fname


@pytest.mark.parametrize("name", sorted(SPEC))
@pytest.mark.parametrize("byte_by_byte", [False, True])
def test_python_round_trip(name: str, byte_by_byte: bool) -> None:
    rng = np.random.default_rng(53000)
    cls = _msg_class(mavlink, name)
    sender = mavlink.MAVLink(None, srcSystem=42, srcComponent=7)
    cases = [_random_fields(name, rng) for _ in range(5)]
    # All zeros except time: MAVLink 2 strips the trailing zero bytes and the parser must zero-fill them.
    cases.append({k: ([0.0] * len(v) if isinstance(v, list) else type(v)(0)) for k, v in cases[0].items()})
    cases[-1]["time_usec"] = 5
    wire = b"".join(bytes(cls(**c).pack(sender)) for c in cases)
    msgs = _parse_all(wire, byte_by_byte)
    assert len(msgs) == len(cases)
    for msg, case in zip(msgs, cases, strict=True):
        assert msg.get_type() == name
        assert msg.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing
        assert msg.get_srcSystem() == 42 and msg.get_srcComponent() == 7
        _assert_fields(msg, case)
    assert len(msgs[-1].get_payload()) < struct.calcsize(cls.unpacker.format)  # trimmed on the wire


def test_parser_rejects_corrupted_frame() -> None:
    sender = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = bytearray(
        _msg_class(mavlink, "THRUST_TORQUE_TARGET")(**SAMPLES["THRUST_TORQUE_TARGET"]).pack(sender)
    )
    frame[12] ^= 0x01
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    assert [m.get_type() for m in parser.parse_buffer(bytes(frame)) or []] == ["BAD_DATA"]


# --- C bindings --------------------------------------------------------------------------------------


def _c_literal(value: Any, ftype: str) -> str:
    if ftype == "float":
        return f"{float(value)!r}f"
    return f"{value}ULL" if ftype == "uint64_t" else f"{value}u"


def _c_program() -> str:
    lines = [
        "#include <stdio.h>",
        '#include "skein/mavlink.h"',
        "static void emit(const mavlink_message_t *msg) {",
        "    uint8_t buf[MAVLINK_MAX_PACKET_LEN];",
        "    uint16_t n = mavlink_msg_to_send_buffer(buf, msg);",
        '    for (uint16_t i = 0; i < n; i++) printf("%02x", buf[i]);',
        '    printf("\\n");',
        "}",
        "int main(void) {",
        "    mavlink_message_t msg;",
    ]
    for name in SPEC:  # declaration order = send order = sequence numbers 0, 1, 2
        args = []
        for fname, ftype, alen in _all_fields(name):
            value = SAMPLES[name][fname]
            if alen:
                lines.append(
                    f"    const float {name.lower()}_{fname}[{alen}] = "
                    f"{{{', '.join(_c_literal(v, ftype) for v in value)}}};"
                )
                args.append(f"{name.lower()}_{fname}")
            else:
                args.append(_c_literal(value, ftype))
        lines.append(f"    mavlink_msg_{name.lower()}_pack(42, 7, &msg, {', '.join(args)});")
        lines.append("    emit(&msg);")
    lines += ["    return 0;", "}"]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def c_headers(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("c")
    generate_c(out)
    return out


@pytest.mark.slow
def test_c_generator_accepts_xml(c_headers: Path) -> None:
    for name in SPEC:
        assert (c_headers / "skein" / f"mavlink_msg_{name.lower()}.h").is_file(), name
    assert (c_headers / "skein" / "mavlink.h").is_file()
    for name, (msg_id, _) in SPEC.items():
        header = (c_headers / "skein" / f"mavlink_msg_{name.lower()}.h").read_text()
        assert f"#define MAVLINK_MSG_ID_{name} {msg_id}\n" in header
        assert f"#define MAVLINK_MSG_ID_{name}_CRC {_msg_class(mavlink, name).crc_extra}\n" in header


@pytest.mark.slow
def test_c_to_python_round_trip(c_headers: Path, tmp_path: Path) -> None:
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc not available")
    src = tmp_path / "pack.c"
    src.write_text(_c_program())
    exe = tmp_path / "pack"
    subprocess.run(
        [
            gcc,
            "-std=c99",
            "-Wall",
            "-Werror",
            "-Wno-address-of-packed-member",
            f"-I{c_headers}",
            str(src),
            "-o",
            str(exe),
        ],
        check=True,
        capture_output=True,
    )
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.split()
    frames = [bytes.fromhex(line) for line in out]
    assert len(frames) == len(SPEC)

    msgs = _parse_all(b"".join(frames))
    sender = mavlink.MAVLink(None, srcSystem=42, srcComponent=7)
    for seq, (frame, msg, name) in enumerate(zip(frames, msgs, SPEC, strict=True)):
        assert frame[0] == 0xFD
        assert msg.get_type() == name
        assert msg.get_srcSystem() == 42 and msg.get_srcComponent() == 7
        _assert_fields(msg, SAMPLES[name])
        # Same values, same sequence number: the Python encoder must emit the very same bytes.
        sender.seq = seq  # pack() does not advance seq (send() does), the C pack does
        assert bytes(_msg_class(mavlink, name)(**SAMPLES[name]).pack(sender)) == frame, name


# --- mavutil helper ----------------------------------------------------------------------------------


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_mavlink_connection_uses_skein_without_global_side_effects() -> None:
    from pymavlink import mavutil

    global_dialect = mavutil.mavlink
    env_before = os.environ.get("MAVLINK20")
    port = _free_udp_port()
    rx = mavlink_dialect.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1)
    tx = mavlink_dialect.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=42, source_component=7)
    try:
        assert rx.mav.__class__ is mavlink.MAVLink and tx.mav.__class__ is mavlink.MAVLink
        sample = SAMPLES["THRUST_TORQUE_TARGET"]
        tx.mav.thrust_torque_target_send(**sample)
        got = rx.recv_match(type="THRUST_TORQUE_TARGET", blocking=True, timeout=5)
        assert got is not None
        assert got.get_srcSystem() == 42 and got.get_srcComponent() == 7
        _assert_fields(got, sample)
        # A common message on the same link keeps working and keeps the Skein parser in place.
        tx.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 0)
        assert rx.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
        assert rx.mav.__class__ is mavlink.MAVLink
    finally:
        rx.close()
        tx.close()
    assert mavutil.mavlink is global_dialect
    assert os.environ.get("MAVLINK20") == env_before


def test_mavlink_connection_refuses_other_dialect() -> None:
    with pytest.raises(TypeError):
        mavlink_dialect.mavlink_connection("udpout:127.0.0.1:9", source_system=1, dialect="common")
