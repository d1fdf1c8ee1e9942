"""Wire codec of the motor-controller link (docs/serial-protocol.md is the normative text).

A frame on the wire is `00 | COBS(type u8, seq u16, body, crc32 u32) | 00`, little-endian. The
parser is incremental and total: any byte string goes in, only frames whose length matches their
type and whose CRC-32 checks come out, and garbage costs at most the frame it touched.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field, fields
from typing import ClassVar

import numpy as np

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0
N_MOTORS = 4
MAX_FRAME = 250            # decoded bytes (type + seq + body + crc), keeps COBS to one overhead byte
MAX_TRAJ_POINTS = 10
CURRENT_NOT_MEASURED = -32768  # int16 sentinel in EncoderReport.current_ma

_HEADER = struct.Struct("<BH")
_CRC = struct.Struct("<I")


class ProtocolError(ValueError):
    """A message that cannot be encoded (field out of range, too many points)."""


# --- ACK / error codes (Ack.code) -------------------------------------------------------------
ACK_CODES: dict[int, str] = {
    0x00: "OK",
    0x01: "OK_CLAMPED",        # accepted, speed clamped to the controller limit
    0x10: "ERR_BAD_LENGTH",    # body length does not match the type
    0x11: "ERR_UNKNOWN_TYPE",
    0x12: "ERR_VERSION",       # HELLO with an unsupported major version
    0x13: "ERR_NOT_READY",     # command before a successful HELLO
    0x20: "ERR_LIMIT",         # target outside the soft limits
    0x21: "ERR_RATE",          # report rate outside [0, max_report_hz]
    0x22: "ERR_TRAJECTORY",    # non-increasing waypoint times or bad point count
    0x23: "ERR_QUEUE_FULL",    # trajectory buffer full
    0x24: "ERR_BAD_ARG",       # other argument out of range (limits min > max, ...)
    0x30: "ERR_ESTOP",         # emergency stop latched; send CLEAR first
    0x31: "ERR_FAULT",         # motor fault latched; send CLEAR first
}
ACK_CODE = {name: code for code, name in ACK_CODES.items()}

# --- status bits (EncoderReport.status) --------------------------------------------------------
STATUS_BITS: dict[str, int] = {
    "ESTOP": 1 << 0,           # emergency stop latched, motors disabled
    "FAULT": 1 << 1,           # motor fault latched (overcurrent, following error)
    "MOVING": 1 << 2,          # at least one motor has not reached its target
    "AT_LIMIT": 1 << 3,        # a motor sits on a soft limit
    "TRAJECTORY": 1 << 4,      # a trajectory is executing
    "RX_ERROR": 1 << 5,        # a host frame failed CRC/length since the last report
    "TX_OVERFLOW": 1 << 6,     # frames were dropped because the TX buffer was full
    "WATCHDOG": 1 << 7,        # host silent past the watchdog; motion stopped
}

# --- asynchronous event codes (Event.code) -----------------------------------------------------
EVENT_CODES: dict[int, str] = {
    0x01: "BOOT",
    0x02: "LIMIT_HIT",
    0x03: "OVERCURRENT",
    0x04: "FOLLOWING_ERROR",
    0x05: "ESTOP_INPUT",       # hardware e-stop input asserted
    0x06: "WATCHDOG",
    0x07: "RX_ERRORS",         # value: total host frames rejected so far
    0x08: "TX_OVERFLOW",       # value: total frames dropped so far
}
EVENT_CODE = {name: code for code, name in EVENT_CODES.items()}


# --- messages --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Message:
    """Base of all frames: `seq` is the sender's frame counter (u16, wraps)."""

    TYPE: ClassVar[int] = -1
    FORMAT: ClassVar[str] = ""
    seq: int

    STRUCT: ClassVar[struct.Struct]   # struct.Struct("<" + FORMAT), set once per class below

    def body(self) -> bytes:
        return self.STRUCT.pack(*self._values())

    def _values(self) -> tuple:
        return tuple(getattr(self, f.name) for f in fields(self)[1:])

    @classmethod
    def from_body(cls, seq: int, body: bytes) -> "Message":
        return cls(seq, *cls.STRUCT.unpack(body))


# host -> controller
@dataclass(frozen=True)
class Hello(Message):
    TYPE: ClassVar[int] = 0x01
    FORMAT: ClassVar[str] = "BB"
    major: int = PROTOCOL_MAJOR
    minor: int = PROTOCOL_MINOR


@dataclass(frozen=True)
class Ping(Message):
    TYPE: ClassVar[int] = 0x02
    FORMAT: ClassVar[str] = "I"
    token: int = 0


def _pack4(values) -> tuple:
    vals = tuple(int(v) for v in values)
    if len(vals) != N_MOTORS:
        raise ProtocolError(f"expected {N_MOTORS} values, got {len(vals)}")
    return vals


@dataclass(frozen=True)
class Move(Message):
    """Position target in encoder counts; max_speed in counts/s, 0 = controller default."""

    TYPE: ClassVar[int] = 0x03
    FORMAT: ClassVar[str] = "4iI"
    target: tuple[int, ...] = (0, 0, 0, 0)
    max_speed: int = 0

    def _values(self) -> tuple:
        return (*_pack4(self.target), int(self.max_speed))

    @classmethod
    def from_body(cls, seq: int, body: bytes) -> "Move":
        v = cls.STRUCT.unpack(body)
        return cls(seq, tuple(v[:4]), v[4])


@dataclass(frozen=True)
class Trajectory(Message):
    """Waypoints (t_offset_us from start_us, counts[4]), linearly interpolated by the controller.

    start_us is on the MCU clock (0 = on reception); append=1 queues behind the current trajectory.
    """

    TYPE: ClassVar[int] = 0x04
    start_us: int = 0
    append: int = 0
    points: tuple[tuple[int, tuple[int, ...]], ...] = ()

    def body(self) -> bytes:
        if not 1 <= len(self.points) <= MAX_TRAJ_POINTS:
            raise ProtocolError(f"trajectory frame holds 1..{MAX_TRAJ_POINTS} points, got {len(self.points)}")
        out = bytearray(struct.pack("<QBB", self.start_us, self.append, len(self.points)))
        for t_us, counts in self.points:
            out += struct.pack("<I4i", t_us, *_pack4(counts))
        return bytes(out)

    @classmethod
    def from_body(cls, seq: int, body: bytes) -> "Trajectory":
        start, append, n = struct.unpack_from("<QBB", body)
        if len(body) != 10 + 20 * n or not 1 <= n <= MAX_TRAJ_POINTS:
            raise struct.error("trajectory length mismatch")
        pts = []
        for i in range(n):
            t, *c = struct.unpack_from("<I4i", body, 10 + 20 * i)
            pts.append((t, tuple(c)))
        return cls(seq, start, append, tuple(pts))


@dataclass(frozen=True)
class Stop(Message):
    """Decelerate to rest within the acceleration limit and hold; clears any trajectory."""

    TYPE: ClassVar[int] = 0x05


@dataclass(frozen=True)
class EStop(Message):
    """Disable the motor drivers at once and latch ESTOP until Clear."""

    TYPE: ClassVar[int] = 0x06


@dataclass(frozen=True)
class Clear(Message):
    """Clear latched ESTOP/FAULT/WATCHDOG; the motors hold their current position."""

    TYPE: ClassVar[int] = 0x07


@dataclass(frozen=True)
class SetRate(Message):
    """Encoder report rate in Hz (0 stops streaming)."""

    TYPE: ClassVar[int] = 0x08
    FORMAT: ClassVar[str] = "H"
    report_hz: int = 500


@dataclass(frozen=True)
class SetLimits(Message):
    """Soft limits in counts and the speed/acceleration caps in counts/s and counts/s^2."""

    TYPE: ClassVar[int] = 0x09
    FORMAT: ClassVar[str] = "4i4iII"
    min_counts: tuple[int, ...] = (0, 0, 0, 0)
    max_counts: tuple[int, ...] = (0, 0, 0, 0)
    max_speed: int = 0
    max_accel: int = 0

    def _values(self) -> tuple:
        return (*_pack4(self.min_counts), *_pack4(self.max_counts),
                int(self.max_speed), int(self.max_accel))

    @classmethod
    def from_body(cls, seq: int, body: bytes) -> "SetLimits":
        v = cls.STRUCT.unpack(body)
        return cls(seq, tuple(v[0:4]), tuple(v[4:8]), v[8], v[9])


# controller -> host
@dataclass(frozen=True)
class Info(Message):
    """Reply to Hello: versions, limits and the MCU time at the reply."""

    TYPE: ClassVar[int] = 0x81
    FORMAT: ClassVar[str] = "BBIBHHQ8s"
    major: int = PROTOCOL_MAJOR
    minor: int = PROTOCOL_MINOR
    firmware: int = 0          # (major << 16) | (minor << 8) | patch
    n_motors: int = N_MOTORS
    max_report_hz: int = 1000
    report_hz: int = 0
    mcu_time_us: int = 0
    device_id: bytes = b"\0" * 8


@dataclass(frozen=True)
class Pong(Message):
    """mcu_time_us: MCU clock when the Ping's last byte was received."""

    TYPE: ClassVar[int] = 0x82
    FORMAT: ClassVar[str] = "IQ"
    token: int = 0
    mcu_time_us: int = 0


@dataclass(frozen=True)
class Ack(Message):
    TYPE: ClassVar[int] = 0x83
    FORMAT: ClassVar[str] = "BHB"
    acked_type: int = 0
    acked_seq: int = 0
    code: int = 0

    @property
    def ok(self) -> bool:
        return self.code < 0x10

    @property
    def code_name(self) -> str:
        return ACK_CODES.get(self.code, f"0x{self.code:02x}")


@dataclass(frozen=True)
class EncoderReport(Message):
    """One encoder sample: counter of reports, MCU time of the sample, counts, currents, status."""

    TYPE: ClassVar[int] = 0x90
    FORMAT: ClassVar[str] = "IQ4i4hH"
    sample: int = 0
    mcu_time_us: int = 0
    counts: tuple[int, ...] = (0, 0, 0, 0)
    current_ma: tuple[int, ...] = (CURRENT_NOT_MEASURED,) * 4
    status: int = 0

    def _values(self) -> tuple:
        return (self.sample, self.mcu_time_us, *_pack4(self.counts),
                *_pack4(self.current_ma), self.status)

    @classmethod
    def from_body(cls, seq: int, body: bytes) -> "EncoderReport":
        v = cls.STRUCT.unpack(body)
        return cls(seq, v[0], v[1], tuple(v[2:6]), tuple(v[6:10]), v[10])


@dataclass(frozen=True)
class Event(Message):
    TYPE: ClassVar[int] = 0x91
    FORMAT: ClassVar[str] = "BBi"
    code: int = 0
    motor: int = 0xFF          # 0..3, or 0xFF for none
    value: int = 0

    @property
    def code_name(self) -> str:
        return EVENT_CODES.get(self.code, f"0x{self.code:02x}")


def with_seq(msg: Message, seq: int) -> Message:
    """`dataclasses.replace(msg, seq=seq)`, the same frozen instance, without replace's field
    introspection and __init__ (~6 us; a sender stamps every frame it sends)."""
    out = object.__new__(type(msg))
    out.__dict__.update(msg.__dict__)
    out.__dict__["seq"] = seq
    return out


MESSAGE_TYPES: dict[int, type[Message]] = {
    cls.TYPE: cls for cls in (Hello, Ping, Move, Trajectory, Stop, EStop, Clear, SetRate, SetLimits,
                              Info, Pong, Ack, EncoderReport, Event)
}


for _cls in MESSAGE_TYPES.values():
    _cls.STRUCT = struct.Struct("<" + _cls.FORMAT)      # Trajectory: "" (its body is built by hand)
del _cls

_BODY_SIZE = {t: (None if c is Trajectory else c.STRUCT.size) for t, c in MESSAGE_TYPES.items()}
# an encoder report is 500 of the ~510 frames a second: header and body in one precompiled struct
_REPORT = struct.Struct("<BH" + EncoderReport.FORMAT)
_REPORT_RAW = _REPORT.size + _CRC.size
assert [f.name for f in fields(EncoderReport)] == \
    ["seq", "sample", "mcu_time_us", "counts", "current_ma", "status"], "update decode_frame"


# --- CRC and COBS ------------------------------------------------------------------------------
def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC (zlib, Ethernet): poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF."""
    return zlib.crc32(data) & 0xFFFFFFFF


_CODE = [bytes((i,)) for i in range(256)]


def cobs_encode(data: bytes) -> bytes:
    """COBS by whole zero-free runs (split at the zeros, one code byte per piece) instead of per
    byte; the output is byte for byte the classic encoder's (tests/devices/test_serial_protocol.py)."""
    data = bytes(data)
    if len(data) < 254:                  # every frame: no piece can need the 0xFF code
        return b"".join([_CODE[len(run) + 1] + run for run in data.split(b"\x00")])
    out: list[bytes] = []
    for run in data.split(b"\x00"):
        while len(run) >= 254:           # 254 non-zero bytes: code 0xFF, which implies no zero
            out += (b"\xff", run[:254])
            run = run[254:]
        out += (_CODE[len(run) + 1], run)
    return b"".join(out)


def cobs_decode(data: bytes) -> bytes | None:
    """None if `data` is not valid COBS (a zero byte or a code running past the end)."""
    n = len(data)
    if not n:
        return b""
    if 0 in data:                        # every byte is a code or inside a block: never 0
        return None
    out = bytearray(data)
    i = out[0]
    if i != 0xFF:
        # each code byte after the first stands where a zero was: overwrite the codes in place
        # (one step per zero, not per byte) and drop the first; a 0xFF code (a 254-byte run,
        # never in a frame of this protocol) takes the general path below
        while i < n:
            code = out[i]
            if code == 0xFF:
                break
            out[i] = 0
            i += code
        else:
            if i > n:
                return None
            del out[0]
            return bytes(out)
    parts: list[bytes] = []
    i = 0
    while i < n:
        code = data[i]
        if i + code > n:
            return None
        parts.append(data[i + 1:i + code])
        i += code
        if code != 0xFF and i < n:
            parts.append(b"\x00")
    return b"".join(parts)


# --- frames ------------------------------------------------------------------------------------
def encode(msg: Message) -> bytes:
    """The bytes to write for one message, delimiters included."""
    if not 0 <= msg.seq <= 0xFFFF:
        raise ProtocolError(f"seq {msg.seq} outside u16")
    try:
        raw = _HEADER.pack(msg.TYPE, msg.seq) + msg.body()
    except struct.error as exc:
        raise ProtocolError(f"{type(msg).__name__}: {exc}") from exc
    raw += _CRC.pack(crc32(raw))
    if len(raw) > MAX_FRAME:
        raise ProtocolError(f"{type(msg).__name__} frame of {len(raw)} bytes exceeds {MAX_FRAME}")
    return b"\x00" + cobs_encode(raw) + b"\x00"


def encode_report(seq: int, sample: int, mcu_time_us: int, counts, current_ma, status: int) -> bytes:
    """`encode(EncoderReport(seq, sample, mcu_time_us, counts, current_ma, status))`, the same
    bytes, without building the message (the emulator's per-report path)."""
    try:
        raw = _REPORT.pack(EncoderReport.TYPE, seq, sample, mcu_time_us, *counts, *current_ma, status)
    except struct.error as exc:
        raise ProtocolError(f"EncoderReport: {exc}") from exc
    return b"\x00" + cobs_encode(raw + _CRC.pack(zlib.crc32(raw))) + b"\x00"


def encode_reports(seq0: int, sample0: int, mcu_time_us: np.ndarray, counts: np.ndarray,
                   current_ma: np.ndarray, status: np.ndarray) -> bytes:
    """The frames of a burst of len(mcu_time_us) encoder reports, seq and sample counting up
    (wrapping) from seq0 and sample0: `encode_report` of each, joined, in one compiled call (a
    firmware's burst). Arrays: int64 [n], [n, 4], [n, 4], [n]."""
    from capture.motors import wire_kernels as K     # compiled on first use, not on import
    mcu = np.ascontiguousarray(mcu_time_us, dtype=np.int64)
    out = np.empty(K.MAX_REPORT_WIRE * len(mcu), dtype=np.uint8)
    size = K.encode_report_frames(int(seq0), int(sample0), mcu, np.ascontiguousarray(counts, dtype=np.int64),
                                  np.ascontiguousarray(current_ma, dtype=np.int64),
                                  np.ascontiguousarray(status, dtype=np.int64), out)
    if size < 0:
        raise ProtocolError("EncoderReport: a field of the burst does not fit its type")
    return out[:size].tobytes()


_MOVE = struct.Struct("<BH" + Move.FORMAT)
_ACK = struct.Struct("<BH" + Ack.FORMAT)


def _frame_of(raw: bytes) -> bytes:
    return b"\x00" + cobs_encode(raw + _CRC.pack(zlib.crc32(raw))) + b"\x00"


def encode_move(seq: int, target, max_speed: int) -> bytes:
    """`encode(Move(seq, target, max_speed))`, the same bytes (and errors), without building
    the message: the host's position targets, 50 a second."""
    if not 0 <= seq <= 0xFFFF:
        raise ProtocolError(f"seq {seq} outside u16")
    try:
        raw = _MOVE.pack(Move.TYPE, seq, *_pack4(target), int(max_speed))
    except struct.error as exc:
        raise ProtocolError(f"Move: {exc}") from exc
    return _frame_of(raw)


def encode_ack(seq: int, acked_type: int, acked_seq: int, code: int) -> bytes:
    """`encode(Ack(seq, acked_type, acked_seq, code))`, the same bytes (and errors), without
    building the message: the emulated firmware's answer to every command."""
    if not 0 <= seq <= 0xFFFF:
        raise ProtocolError(f"seq {seq} outside u16")
    try:
        raw = _ACK.pack(Ack.TYPE, seq, acked_type, acked_seq, code)
    except struct.error as exc:
        raise ProtocolError(f"Ack: {exc}") from exc
    return _frame_of(raw)


def decode_frame(raw: bytes) -> Message | str:
    """A decoded (un-COBSed) frame -> message, or the name of the counter its failure goes to."""
    n = len(raw)
    if n < _HEADER.size + _CRC.size:
        return "short_frames"
    if zlib.crc32(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
        return "crc_errors"
    mtype = raw[0]
    if mtype == EncoderReport.TYPE and n == _REPORT_RAW:     # the stream's bulk: one unpack
        v = _REPORT.unpack_from(raw)
        # the frozen dataclass's __init__ (one object.__setattr__ per field) bypassed: the
        # same instance, built in a third of the time
        msg = object.__new__(EncoderReport)
        msg.__dict__.update(seq=v[1], sample=v[2], mcu_time_us=v[3], counts=v[4:8],
                            current_ma=v[8:12], status=v[12])
        return msg
    cls = MESSAGE_TYPES.get(mtype)
    if cls is None:
        return "unknown_types"
    seq = raw[1] | raw[2] << 8
    body = raw[3:-4]
    size = _BODY_SIZE[mtype]
    if size is not None and len(body) != size:
        return "length_errors"
    try:
        return cls.from_body(seq, body)
    except (struct.error, ValueError):
        return "length_errors"


@dataclass
class ParserStats:
    frames: int = 0            # valid frames decoded
    crc_errors: int = 0
    cobs_errors: int = 0       # bytes between delimiters that are not valid COBS
    short_frames: int = 0
    length_errors: int = 0
    unknown_types: int = 0
    oversize: int = 0          # runs longer than any frame (discarded up to the next delimiter)
    bytes_in: int = 0
    bytes_discarded: int = 0

    @property
    def errors(self) -> int:
        return (self.crc_errors + self.cobs_errors + self.short_frames + self.length_errors
                + self.unknown_types + self.oversize)


@dataclass
class StreamParser:
    """Incremental frame parser; `feed` never raises and returns the valid messages in order."""

    stats: ParserStats = field(default_factory=ParserStats)
    _buf: bytearray = field(default_factory=bytearray)
    _overflow: bool = False

    _MAX_ENCODED: ClassVar[int] = MAX_FRAME + MAX_FRAME // 254 + 2

    def feed(self, data: bytes) -> list[Message]:
        out: list[Message] = []
        self.stats.bytes_in += len(data)
        runs = bytes(data).split(b"\x00")
        tail = runs.pop()                    # after the last delimiter: the next frame's start
        for k, run in enumerate(runs):
            if k == 0 and (self._buf or self._overflow):
                self._append(run)            # completes the frame begun in an earlier feed
                self._finish(out)
            elif len(run) > self._MAX_ENCODED:
                self.stats.oversize += 1
                self.stats.bytes_discarded += len(run)
            elif run:                        # empty: two delimiters in a row, a no-op
                self._frame(run, out)
        self._append(tail)
        return out

    def reset(self) -> None:
        """Forget a partial frame (after a reconnect)."""
        self.stats.bytes_discarded += len(self._buf)
        self._buf.clear()
        self._overflow = False

    def _append(self, chunk: bytes) -> None:
        if self._overflow:
            self.stats.bytes_discarded += len(chunk)
            return
        self._buf += chunk
        if len(self._buf) > self._MAX_ENCODED:
            self.stats.oversize += 1
            self.stats.bytes_discarded += len(self._buf)
            self._buf.clear()
            self._overflow = True

    def _finish(self, out: list[Message]) -> None:
        if self._overflow:
            self._overflow = False
            return
        if not self._buf:
            return                       # empty frame between two delimiters: a no-op
        encoded = bytes(self._buf)
        self._buf.clear()
        self._frame(encoded, out)

    def _frame(self, encoded: bytes, out: list[Message]) -> None:
        raw = cobs_decode(encoded)
        if raw is None:
            self.stats.cobs_errors += 1
            self.stats.bytes_discarded += len(encoded)
            return
        result = decode_frame(raw)
        if isinstance(result, str):
            setattr(self.stats, result, getattr(self.stats, result) + 1)
            self.stats.bytes_discarded += len(encoded)
            return
        self.stats.frames += 1
        out.append(result)


def unwrap(prev: int | None, value: int, bits: int) -> int:
    """Extend a wrapping counter: the unwrapped value nearest to `prev` (forward-biased)."""
    if prev is None:
        return value
    mod = 1 << bits
    delta = (value - prev) % mod
    if delta >= mod // 2:
        delta -= mod
    return prev + delta
