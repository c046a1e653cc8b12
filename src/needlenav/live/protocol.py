"""The OpenIGTLink face of live tracking (CONTRACTS §7): device names, messages, decoding.

Tracker side, per log row: one TRANSFORM per sensor i that has a sample (default device
``Sensor{i}ToTracker``; position = the translation, mm, tracker frame; the z column = the
5-DoF axis), then the STRING ``Encoders`` = ``"t,l1,…,lN"`` (s, mm), which closes the row.
The STRING ``EndOfLog`` ends the stream.

Back, per row and segment i: a TRANSFORM ``NeedleTip{i}ToTracker`` (the tip frame in the
tracker frame, torsion included: the rotation of the estimate's quaternion, the translation
of its position) and a STRING ``NeedleTip{i}Status`` = ``"t=…;roll_deg=…;pos_std_mm=…;gap=0|1"``
(the estimate's roll and position SD, and whether the row is the first after a reconnect).

A sensor without an axis (a log without ``s{i}_u*`` columns replayed by ``--serve-log``)
is sent with an all-zero 3×3 block: the receiver takes a z column whose norm is not 1
(±1e-2, the log reader's tolerance for axes) as "no axis". A real 5/6-DoF tracker always
sends a rotation, so its axis is recorded.

The wire format is pyigtl's: :func:`transform_message` / :func:`string_message` are its
message classes with header version 2 (the v3 header with the extended header, which
Slicer's OpenIGTLinkIF reads). On the per-row path, :func:`pack_tip` / :func:`pack_string`
produce the same bytes, and :class:`MessageDecoder` reads TRANSFORM and STRING bodies the
way pyigtl's ``unpack`` does (v1 and v2 headers, metadata skipped; any other type through
pyigtl itself) — a measured ≈0.2 ms per row saved (see the comment at the packers); the
tests check both against pyigtl byte for byte. The CRC-64 of a received message is not
checked (pyigtl does not check it either; TCP already does).
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pyigtl
from pyigtl.messages import CRC64, MessageBase, _igtl_nanosec_to_frac

ENCODERS = "Encoders"
END_OF_LOG = "EndOfLog"
HEADER_VERSION = 2
#: largest body accepted (bytes): a TRANSFORM is 60, a STRING a few hundred; an image
#: from a misconfigured sender must not make the client allocate gigabytes
MAX_BODY = 16 * 2**20


def default_sensor_devices(n_segments: int) -> list[str]:
    """``["Sensor1ToTracker", …]`` for ``n_segments`` segments."""
    return [f"Sensor{i}ToTracker" for i in range(1, n_segments + 1)]


def tip_device(i: int) -> str:
    """The TRANSFORM device of segment ``i`` (1-based) sent back: ``NeedleTip{i}ToTracker``."""
    return f"NeedleTip{i}ToTracker"


def tip_status_device(i: int) -> str:
    """The STRING device of segment ``i`` (1-based) sent back: ``NeedleTip{i}Status``."""
    return f"NeedleTip{i}Status"


class MalformedMessage(ValueError):
    """A message whose content cannot be used (counted and skipped, never shown as an error)."""


# ---------------------------------------------------------------------------- building

def _complete_frame(axis: np.ndarray) -> np.ndarray:
    """ndarray(3, 3) rotation whose z column is the unit vector ``axis``."""
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def sensor_matrix(position, axis=None) -> np.ndarray:
    """ndarray(4, 4) of one sensor sample: translation ``position`` (3,), z column ``axis``
    (3,) or, without an axis (None or NaN), an all-zero 3×3 block."""
    M = np.eye(4)
    M[:3, 3] = position
    if axis is None or not np.isfinite(axis).all():
        M[:3, :3] = 0.0
    else:
        M[:3, :3] = _complete_frame(np.asarray(axis, dtype=float))
    return M


def _tip_values(position, quaternion) -> list[float]:
    """The 12 TRANSFORM values (R11 R21 R31 R12 … R33 TX TY TZ, OpenIGTLink's column order) of a
    tip frame: plain floats, no array (this runs for every segment of every row)."""
    w, x, y, z = (float(v) for v in quaternion)
    px, py, pz = (float(v) if math.isfinite(v) else 0.0 for v in position)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(n) and n > 0):
        return [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, px, py, pz]
    w, x, y, z = w / n, x / n, y / n, z / n
    return [1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y),
            2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x),
            2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y),
            px, py, pz]


def tip_matrix(position, quaternion) -> np.ndarray:
    """ndarray(4, 4) tip frame in the tracker frame from position (3,) and quaternion (4,)
    w, x, y, z (scalar first); the identity rotation when the estimate has none (NaN)."""
    v = _tip_values(position, quaternion)
    M = np.eye(4)
    M[:3, :3] = np.reshape(v[:9], (3, 3)).T
    M[:3, 3] = v[9:]
    return M


# The answers are packed here rather than by pyigtl's ``MessageBase.pack``: that costs ≈28 µs a
# message (numpy element access, a 32-step loop for the timestamp's fraction), 0.23 ms of the
# ≈1 ms budget per four-segment row (measured, benchmarks/bench_track_latency.py). The bytes
# are pyigtl's own — header version 2, empty metadata, pyigtl's CRC-64 — and
# tests/test_track_live.py checks them equal to ``pack()`` of the pyigtl messages below.
_HEADER = struct.Struct(">H12s20sIIQQ")
_EXTENDED = struct.pack(">HHII", 12, 2, 0, 0)  # 12-byte extended header; 2-byte metadata header
_NO_METADATA = struct.pack(">H", 0)
_TRANSFORM = struct.Struct(">12f")


def timestamp_fields(timestamp: float) -> tuple[int, int]:
    """(seconds, 32-bit fraction) of an OpenIGTLink timestamp, as pyigtl computes them."""
    ts = max(float(timestamp), 0.0)
    sec = int(ts)
    return sec, _igtl_nanosec_to_frac(int((ts - sec) * 10**9))


def _pack(mtype: bytes, device: str, content: bytes, stamp: tuple[int, int]) -> bytes:
    body = _EXTENDED + content + _NO_METADATA
    return _HEADER.pack(HEADER_VERSION, mtype, device.encode("utf8"), stamp[0], stamp[1], len(body),
                        CRC64(body)) + body


def pack_transform(device: str, matrix, stamp: tuple[int, int]) -> bytes:
    """The bytes of :func:`transform_message` (``stamp`` from :func:`timestamp_fields`)."""
    m = np.asarray(matrix, dtype=float)
    return _pack(b"TRANSFORM", device, _TRANSFORM.pack(*m[:3, :3].T.ravel().tolist(), *m[:3, 3].tolist()), stamp)


def pack_tip(device: str, position, quaternion, stamp: tuple[int, int]) -> bytes:
    """The bytes of the TRANSFORM of :func:`tip_matrix` (``pack_transform(device,
    tip_matrix(position, quaternion), stamp)``, without building the matrix)."""
    return _pack(b"TRANSFORM", device, _TRANSFORM.pack(*_tip_values(position, quaternion)), stamp)


def pack_string(device: str, text: str, stamp: tuple[int, int]) -> bytes:
    """The bytes of :func:`string_message` (ASCII when it can be, else UTF-8, as pyigtl)."""
    encoded, encoding = MessageBase.encode_text(text)
    return _pack(b"STRING", device, struct.pack(">HH", encoding, len(encoded)) + encoded, stamp)


def transform_message(device: str, matrix: np.ndarray, timestamp: float) -> pyigtl.TransformMessage:
    msg = pyigtl.TransformMessage(matrix, timestamp=max(float(timestamp), 0.0), device_name=device)
    msg.header_version = HEADER_VERSION
    return msg


def string_message(device: str, text: str, timestamp: float) -> pyigtl.StringMessage:
    msg = pyigtl.StringMessage(text, timestamp=max(float(timestamp), 0.0), device_name=device)
    msg.header_version = HEADER_VERSION
    return msg


def format_encoders(t: float, lengths) -> str:
    """``"t,l1,…,lN"`` with every float written exactly (``repr``: round-trips float64)."""
    return ",".join(repr(float(v)) for v in [t, *lengths])


def format_status(t: float, roll_deg: float, pos_std_mm: float, gap: bool) -> str:
    return f"t={t:.6f};roll_deg={roll_deg:.4f};pos_std_mm={pos_std_mm:.4f};gap={int(bool(gap))}"


# ---------------------------------------------------------------------------- reading

def parse_encoders(text: str, n_segments: int) -> tuple[float, np.ndarray]:
    """``(t, lengths ndarray(N))`` of an ``Encoders`` string; MalformedMessage when it is not
    ``N + 1`` finite comma-separated numbers."""
    parts = str(text).strip().split(",")
    if len(parts) != n_segments + 1:
        raise MalformedMessage(f"expected t and {n_segments} lengths, got {len(parts)} fields")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise MalformedMessage(f"not numbers: {text[:60]!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise MalformedMessage(f"not finite: {text[:60]!r}")
    return vals[0], np.array(vals[1:])


def parse_sensor(matrix) -> tuple[np.ndarray, np.ndarray]:
    """``(position (3,), axis (3,))`` of a sensor TRANSFORM's matrix; the axis is NaN when the z
    column is not a unit vector; MalformedMessage for a non-finite position."""
    M = np.asarray(matrix, dtype=float)
    px, py, pz = M[0, 3], M[1, 3], M[2, 3]
    if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)):
        raise MalformedMessage("non-finite translation")
    ux, uy, uz = M[0, 2], M[1, 2], M[2, 2]
    n = math.sqrt(ux * ux + uy * uy + uz * uz)  # NaN when a component is
    if abs(n - 1.0) <= 1e-2:
        return np.array([px, py, pz]), np.array([ux, uy, uz])
    return np.array([px, py, pz]), np.full(3, np.nan)


class Transform:
    """A decoded TRANSFORM's content: ``matrix`` ndarray(4, 4) (float32 values)."""

    __slots__ = ("matrix",)

    def __init__(self, matrix):
        self.matrix = matrix


class Text:
    """A decoded STRING's content: ``string``."""

    __slots__ = ("string",)

    def __init__(self, string):
        self.string = string


_EXT = struct.Struct(">HHII")
_STRING_HEAD = struct.Struct(">HH")


def _content(version: int, body: bytes) -> bytes:
    """The content of a body: without the v2 extended header and metadata (as pyigtl's unpack)."""
    if version <= 1:
        return body
    ext_size, meta_header, meta_body, _id = _EXT.unpack_from(body)
    meta = meta_header + meta_body
    return body[ext_size:len(body) - meta] if meta else body[ext_size:]


def _unpack(version: int, mtype: str, body: bytes):
    """The message content of a body: :class:`Transform` / :class:`Text` for the two types
    tracking reads (unpacked here: pyigtl's unpack costs ≈20 µs a message, the same
    measured reason as the packers above; tests check both equal), pyigtl's message for
    any other type it knows, None for a type it does not know or a corrupt body."""
    try:
        if mtype == "TRANSFORM":
            v = _TRANSFORM.unpack_from(_content(version, body))
            return Transform(np.array([[v[0], v[3], v[6], v[9]], [v[1], v[4], v[7], v[10]],
                                       [v[2], v[5], v[8], v[11]], [0.0, 0.0, 0.0, 1.0]]))
        if mtype == "STRING":
            c = _content(version, body)
            encoding, n = _STRING_HEAD.unpack_from(c)
            if encoding not in (MessageBase.IANA_CHARACTER_SET_ASCII, MessageBase.IANA_CHARACTER_SET_UTF8):
                return None
            return Text(c[4:4 + n].decode("ascii" if encoding == MessageBase.IANA_CHARACTER_SET_ASCII else "utf8"))
    except (struct.error, UnicodeDecodeError):
        return None
    msg = MessageBase.create_message(mtype)
    if msg is None:
        return None
    try:
        msg.unpack({"header_version": version, "message_type": mtype, "device_name": "", "timestamp": 0.0}, body)
    except Exception:  # a corrupt body of a known type: unusable, the stream stays in step
        return None
    return msg


class MessageDecoder:
    """Cuts a TCP byte stream into messages, in arrival order.

    ``feed(data) -> list`` of ``(device_name, message_type, content_or_None, timestamp)``
    (see :func:`_unpack`; the timestamp in seconds, ``sec + frac / 2**32``). The content is
    None for a type that cannot be unpacked (its body is skipped, the stream stays in step).
    A header announcing a body over :data:`MAX_BODY` raises MalformedMessage (the stream
    cannot be resynchronised: the caller drops the connection).
    """

    def __init__(self):
        self.buf = bytearray()
        self.header = None

    def feed(self, data: bytes) -> list:
        self.buf += data
        buf, pos, out = self.buf, 0, []
        H = _HEADER.size
        while True:
            if self.header is None:
                if len(buf) - pos < H:
                    break
                version, mtype, device, sec, frac, size, _crc = _HEADER.unpack_from(buf, pos)
                try:
                    mtype = mtype.decode().rstrip(" \t\r\n\0")
                    device = device.decode().rstrip(" \t\r\n\0")
                except UnicodeDecodeError:
                    raise MalformedMessage("bad OpenIGTLink header (not text)") from None
                pos += H
                if size > MAX_BODY:
                    raise MalformedMessage(f"message body of {size} bytes")
                self.header = (version, mtype, device, sec + frac / 2**32, size)
            version, mtype, device, ts, size = self.header
            if len(buf) - pos < size:
                break
            body = bytes(buf[pos:pos + size])
            pos += size
            self.header = None
            out.append((device, mtype, _unpack(version, mtype, body), ts))
        del buf[:pos]  # once per feed: consumed bytes are not moved message by message
        return out
