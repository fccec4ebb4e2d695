"""Generate every consumer of the serial protocol spec from ``serial_v1.toml``.

PX4 generates its message headers from ``msg/*.msg``; we do the same so the firmware's C
header and the Python dataclasses can never disagree with the spec or with each other.

    python -m protocol.gen           # rewrite the generated files
    python -m protocol.gen --check   # exit 1 if a generated file is stale (used by make test)
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SPEC_PATH = Path(__file__).resolve().parent / "serial_v1.toml"
C_HEADER_PATH = ROOT / "firmware_zumo" / "core" / "udssc_proto.h"
PY_MODULE_PATH = Path(__file__).resolve().parent / "serial_messages.py"

C_TYPES = {
    "int8": ("int8_t", 1, "b"),
    "uint8": ("uint8_t", 1, "B"),
    "int16": ("int16_t", 2, "h"),
    "uint16": ("uint16_t", 2, "H"),
    "int32": ("int32_t", 4, "i"),
    "uint32": ("uint32_t", 4, "I"),
}


@dataclass(frozen=True)
class Field:
    name: str
    type: str
    unit: str
    scale: float
    min: int
    max: int


@dataclass(frozen=True)
class Message:
    name: str
    id: int
    direction: str
    doc: str
    ack: bool
    fields: tuple[Field, ...]

    @property
    def payload_len(self) -> int:
        return sum(C_TYPES[f.type][1] for f in self.fields)

    @property
    def class_name(self) -> str:
        return "".join(part.capitalize() for part in self.name.split("_"))


class SpecError(ValueError):
    """The spec itself is inconsistent (a duplicate id, a range outside the C type, ...)."""


def load_spec(path: Path = SPEC_PATH) -> dict:
    """Load and validate the TOML spec; returns the raw dict plus parsed ``messages``."""
    with path.open("rb") as f:
        raw = tomllib.load(f)
    messages = []
    seen_ids: set[int] = set()
    for m in raw["message"]:
        fields = tuple(Field(**f) for f in m["fields"])
        msg = Message(m["name"], m["id"], m["direction"], m["doc"], m.get("ack", False), fields)
        if msg.id in seen_ids:
            raise SpecError(f"duplicate message id 0x{msg.id:02x} ({msg.name})")
        seen_ids.add(msg.id)
        if msg.direction not in ("host_to_fw", "fw_to_host"):
            raise SpecError(f"{msg.name}: direction must be host_to_fw or fw_to_host")
        if msg.payload_len > raw["max_payload_bytes"]:
            raise SpecError(f"{msg.name}: payload {msg.payload_len} B > max_payload_bytes")
        for f in fields:
            if f.type not in C_TYPES:
                raise SpecError(f"{msg.name}.{f.name}: unknown type {f.type}")
            bits = 8 * C_TYPES[f.type][1]
            lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if f.type[0] == "i" else (0, (1 << bits) - 1)
            if not lo <= f.min <= f.max <= hi:
                raise SpecError(f"{msg.name}.{f.name}: range [{f.min}, {f.max}] does not fit {f.type}")
        messages.append(msg)
    raw["messages"] = messages
    return raw


def _c_literal(value: int, ctype: str) -> str:
    if ctype == "int32" and value == -(1 << 31):
        return "(-2147483647L - 1)"
    suffix = "UL" if ctype == "uint32" else ("L" if ctype == "int32" else "")
    return f"{value}{suffix}"


def render_c_header(spec: dict) -> str:
    out: list[str] = []
    w = out.append
    w("/* generated from protocol/serial_v1.toml by protocol/gen.py -- do not edit */")
    w("#ifndef UDSSC_PROTO_H")
    w("#define UDSSC_PROTO_H")
    w("")
    w("#include <stdint.h>")
    w("")
    w(f"#define UDSSC_PROTO_VERSION {spec['version']}u")
    w(f"#define UDSSC_HEADER_BYTES {spec['header_bytes']}u")
    w(f"#define UDSSC_CRC_BYTES {spec['crc_bytes']}u")
    w(f"#define UDSSC_MAX_PAYLOAD_BYTES {spec['max_payload_bytes']}u")
    w("#define UDSSC_MAX_FRAME_BYTES (UDSSC_HEADER_BYTES + UDSSC_MAX_PAYLOAD_BYTES + UDSSC_CRC_BYTES)")
    w(f"#define UDSSC_MAX_ENCODED_FRAME_BYTES {spec['max_encoded_frame_bytes']}u")
    w("")
    w("/* nack reasons */")
    for name, value in spec["nack_reasons"].items():
        w(f"#define UDSSC_NACK_{name.upper()} {value}u")
    w("")
    w("/* telemetry status_flags bits */")
    for name, value in spec["status_flags"].items():
        w(f"#define UDSSC_STATUS_{name.upper()} 0x{value:04x}u")
    w("")
    w("/* defaults after reset */")
    for name, value in spec["defaults"].items():
        w(f"#define UDSSC_DEFAULT_{name.upper()} {value}u")
    w("")
    w("/* little-endian field access: explicit byte order, never packed structs */")
    w("static inline void udssc_put_u16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }")
    w("static inline void udssc_put_u32(uint8_t *p, uint32_t v) {")
    w("    p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); p[2] = (uint8_t)(v >> 16); p[3] = (uint8_t)(v >> 24);")
    w("}")
    w("static inline uint16_t udssc_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }")
    w("static inline uint32_t udssc_get_u32(const uint8_t *p) {")
    w("    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);")
    w("}")
    for msg in spec["messages"]:
        up = msg.name.upper()
        w("")
        w(f"/* {msg.name} (0x{msg.id:02x}, {msg.direction}): {msg.doc} */")
        w(f"#define UDSSC_MSG_{up} 0x{msg.id:02x}u")
        w(f"#define UDSSC_LEN_{up} {msg.payload_len}u")
        w(f"#define UDSSC_ACK_{up} {1 if msg.ack else 0}u")
        for f in msg.fields:
            w(f"#define UDSSC_{up}_{f.name.upper()}_MIN {_c_literal(f.min, f.type)}  /* [{f.unit}] x{f.scale} */")
            w(f"#define UDSSC_{up}_{f.name.upper()}_MAX {_c_literal(f.max, f.type)}")
        w("typedef struct {")
        if not msg.fields:
            w("    uint8_t unused_;")
        for f in msg.fields:
            w(f"    {C_TYPES[f.type][0]} {f.name};  /* [{f.unit}] */")
        w(f"}} udssc_{msg.name}_t;")
        # encode
        w(f"static inline uint8_t udssc_{msg.name}_encode(const udssc_{msg.name}_t *m, uint8_t *buf) {{")
        if not msg.fields:
            w("    (void)m; (void)buf;")
        off = 0
        for f in msg.fields:
            ctype, size, _ = C_TYPES[f.type]
            if size == 1:
                w(f"    buf[{off}] = (uint8_t)m->{f.name};")
            else:
                w(f"    udssc_put_u{size * 8}(buf + {off}, (uint{size * 8}_t)m->{f.name});")
            off += size
        w(f"    return {msg.payload_len}u;")
        w("}")
        # decode
        w(f"static inline void udssc_{msg.name}_decode(const uint8_t *buf, udssc_{msg.name}_t *m) {{")
        if not msg.fields:
            w("    (void)buf; m->unused_ = 0;")
        off = 0
        for f in msg.fields:
            ctype, size, _ = C_TYPES[f.type]
            if size == 1:
                w(f"    m->{f.name} = ({ctype})buf[{off}];")
            else:
                w(f"    m->{f.name} = ({ctype})udssc_get_u{size * 8}(buf + {off});")
            off += size
        w("}")
        # range check
        w("/* 0 when every field is in range, else 1 + the index of the first offending field */")
        w(f"static inline uint8_t udssc_{msg.name}_check_range(const udssc_{msg.name}_t *m) {{")
        checks = 0
        for i, f in enumerate(msg.fields):
            bits = 8 * C_TYPES[f.type][1]
            lo_full = -(1 << (bits - 1)) if f.type[0] == "i" else 0
            hi_full = (1 << (bits - 1)) - 1 if f.type[0] == "i" else (1 << bits) - 1
            conds = []
            if f.min > lo_full:
                conds.append(f"m->{f.name} < UDSSC_{up}_{f.name.upper()}_MIN")
            if f.max < hi_full:
                conds.append(f"m->{f.name} > UDSSC_{up}_{f.name.upper()}_MAX")
            if conds:
                w(f"    if ({' || '.join(conds)}) return {i + 1}u;")
                checks += 1
        if checks == 0:
            w("    (void)m;")
        w("    return 0u;")
        w("}")
    w("")
    w("#endif /* UDSSC_PROTO_H */")
    return "\n".join(out) + "\n"


def render_python(spec: dict) -> str:
    out: list[str] = []
    w = out.append
    w('"""generated from protocol/serial_v1.toml by protocol/gen.py -- do not edit.')
    w("")
    w("One frozen dataclass per serial message; field values are raw wire integers")
    w("(physical value = raw * scale). Use protocol.serial to encode and decode frames.")
    w('"""')
    w("")
    w("from __future__ import annotations")
    w("")
    w("from dataclasses import dataclass")
    w("from typing import ClassVar")
    w("")
    w(f"PROTOCOL_VERSION = {spec['version']}")
    w(f"HEADER_BYTES = {spec['header_bytes']}")
    w(f"CRC_BYTES = {spec['crc_bytes']}")
    w(f"MAX_PAYLOAD_BYTES = {spec['max_payload_bytes']}")
    w("MAX_FRAME_BYTES = HEADER_BYTES + MAX_PAYLOAD_BYTES + CRC_BYTES")
    w(f"MAX_ENCODED_FRAME_BYTES = {spec['max_encoded_frame_bytes']}")
    w("")
    w("NACK_REASONS = {")
    for name, value in spec["nack_reasons"].items():
        w(f"    {value}: {name!r},")
    w("}")
    for name, value in spec["nack_reasons"].items():
        w(f"NACK_{name.upper()} = {value}")
    w("")
    for name, value in spec["status_flags"].items():
        w(f"STATUS_{name.upper()} = 0x{value:04x}")
    w("")
    for name, value in spec["defaults"].items():
        w(f"DEFAULT_{name.upper()} = {value}")
    w("")
    w("")
    w("@dataclass(frozen=True)")
    w("class FieldSpec:")
    w("    name: str")
    w("    struct_code: str")
    w("    unit: str")
    w("    scale: float")
    w("    min: int")
    w("    max: int")
    for msg in spec["messages"]:
        w("")
        w("")
        w("@dataclass(frozen=True)")
        w(f"class {msg.class_name}:")
        w(f'    """{msg.doc}"""')
        w("")
        w(f"    ID: ClassVar[int] = 0x{msg.id:02x}")
        w(f"    NAME: ClassVar[str] = {msg.name!r}")
        w(f"    DIRECTION: ClassVar[str] = {msg.direction!r}")
        w(f"    ACK: ClassVar[bool] = {msg.ack}")
        w(f"    STRUCT: ClassVar[str] = {'<' + ''.join(C_TYPES[f.type][2] for f in msg.fields)!r}")
        w("    FIELDS: ClassVar[tuple[FieldSpec, ...]] = (")
        for f in msg.fields:
            w(
                f"        FieldSpec({f.name!r}, {C_TYPES[f.type][2]!r}, {f.unit!r}, {f.scale!r}, {f.min}, {f.max}),"
            )
        w("    )")
        for f in msg.fields:
            w(f"    {f.name}: int = 0")
    w("")
    w("")
    w("ALL_MESSAGES = (")
    for m in spec["messages"]:
        w(f"    {m.class_name},")
    w(")")
    w("MESSAGES_BY_ID = {m.ID: m for m in ALL_MESSAGES}")
    w("MESSAGES_BY_NAME = {m.NAME: m for m in ALL_MESSAGES}")
    return "\n".join(out) + "\n"


def outputs(spec: dict) -> dict[Path, str]:
    return {C_HEADER_PATH: render_c_header(spec), PY_MODULE_PATH: render_python(spec)}


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail if a generated file is stale")
    args = parser.parse_args(argv)
    stale = []
    for path, text in outputs(load_spec()).items():
        current = path.read_text() if path.exists() else None
        if current == text:
            continue
        if args.check:
            stale.append(path)
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            print(f"wrote {_rel(path)}")
    for path in stale:
        print(f"stale generated file: {_rel(path)} (run: python -m protocol.gen)", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
