"""A minimal ULog writer for the tests, written from the ULog file-format description of PX4
(pyulog reads ULog; the tests need to write it): the 16-byte file header (magic, version 1,
start timestamp), the flag-bits message, one format and one subscription message per topic,
then the data messages in time order (a topic's rows in the order given).  Message framing: uint16 size (little endian, without the
3-byte header), uint8 type, payload."""

import struct

MAGIC = b"ULog\x01\x12\x35"
_CODES = {"uint64_t": "Q", "float": "f", "double": "d", "uint8_t": "B", "int32_t": "i", "uint32_t": "I"}


def _msg(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def _codes(fields):
    out = ""
    for typ, _ in fields:
        base, _, n = typ.partition("[")
        out += _CODES[base] * (int(n.rstrip("]")) if n else 1)
    return "<" + out


def write_ulog(path, topics: dict, start_us: int = 0) -> None:
    """``topics``: name -> (fields, rows), ``fields`` a list of (type, name) with the first
    ``("uint64_t", "timestamp")``, e.g. ``("float[4]", "q")``; ``rows`` tuples of flattened values
    in field order, timestamps in microseconds."""
    out = bytearray(MAGIC + bytes([1]) + struct.pack("<Q", start_us))
    out += _msg("B", bytes(8) + bytes(8) + struct.pack("<3Q", 0, 0, 0))  # flag bits: nothing set
    out += _msg("I", bytes([len("char[7] sys_name")]) + b"char[7] sys_name" + b"nmpcgen")
    for name, (fields, _) in topics.items():
        out += _msg("F", (name + ":" + "".join(f"{t} {n};" for t, n in fields)).encode())
    for msg_id, name in enumerate(topics):
        out += _msg("A", struct.pack("<BH", 0, msg_id) + name.encode())
    records = []
    for msg_id, (name, (fields, rows)) in enumerate(topics.items()):
        code = _codes(fields)
        latest = 0
        for i, row in enumerate(rows):  # interleaved by time, each topic kept in its own order
            latest = max(latest, int(row[0]))
            records.append((latest, msg_id, i, struct.pack("<H", msg_id) + struct.pack(code, *row)))
    for *_, payload in sorted(records, key=lambda r: r[:3]):
        out += _msg("D", payload)
    with open(path, "wb") as fh:
        fh.write(bytes(out))
