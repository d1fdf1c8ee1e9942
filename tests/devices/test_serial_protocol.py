"""Wire codec: round trips, reference vectors, and a parser that survives any byte stream."""

from __future__ import annotations

import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from capture.motors import protocol as P

EXAMPLES = [
    P.Hello(0),
    P.Ping(1, 0xDEADBEEF),
    P.Move(2, (1, -2, 300000, -2**31), 4000),
    P.Trajectory(3, 123456789, 1, tuple((i * 1000, (i, -i, 2 * i, 0)) for i in range(10))),
    P.Stop(4), P.EStop(5), P.Clear(6), P.SetRate(7, 500),
    P.SetLimits(8, (-5000,) * 4, (5000,) * 4, 4000, 100000),
    P.Info(9, 1, 0, 0x000301, 4, 2000, 0, 2**40, b"ABCDEFGH"),
    P.Pong(10, 7, 2**63),
    P.Ack(11, 0x03, 2, 0x20),
    P.EncoderReport(0xFFFF, 2**32 - 1, 7345678, (1, 2, -3, 2**31 - 1), (150, -1, 0, P.CURRENT_NOT_MEASURED), 0x05),
    P.Event(13, 0x03, 2, -17),
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    wire = P.encode(msg)
    assert wire[0] == 0 and wire[-1] == 0 and 0 not in wire[1:-1]
    assert P.StreamParser().feed(wire) == [msg]


def test_reference_vectors():
    # CRC-32/ISO-HDLC check value, and the COBS examples of the protocol document
    assert P.crc32(b"123456789") == 0xCBF43926
    assert P.cobs_encode(b"\x00") == b"\x01\x01"
    assert P.cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert P.cobs_encode(bytes(range(1, 255))) == b"\xff" + bytes(range(1, 255)) + b"\x01"
    # the worked example in docs/serial-protocol.md
    assert P.encode(P.Ping(5, 1)).hex(" ") == "00 03 02 05 02 01 01 01 05 81 38 82 e2 00"


def test_bad_messages_raise_protocol_error():
    with pytest.raises(P.ProtocolError):
        P.encode(P.Move(0, (1, 2, 3), 0))
    with pytest.raises(P.ProtocolError):
        P.encode(P.Ping(70000, 1))
    with pytest.raises(P.ProtocolError):
        P.encode(P.Trajectory(0, 0, 0, tuple((i, (0, 0, 0, 0)) for i in range(11))))
    with pytest.raises(P.ProtocolError):
        P.encode(P.SetRate(0, -1))


def test_wrong_length_and_unknown_type_are_counted_not_decoded():
    parser = P.StreamParser()
    raw = bytes([P.SetRate.TYPE, 1, 0, 0xF4, 0x01, 0x00])           # body one byte too long
    bad_len = b"\x00" + P.cobs_encode(raw + P.crc32(raw).to_bytes(4, "little")) + b"\x00"
    raw = bytes([0x55, 1, 0])
    unknown = b"\x00" + P.cobs_encode(raw + P.crc32(raw).to_bytes(4, "little")) + b"\x00"
    assert parser.feed(bad_len + unknown + P.encode(P.Stop(3))) == [P.Stop(3)]
    assert parser.stats.length_errors == 1 and parser.stats.unknown_types == 1


def test_oversize_run_is_discarded_and_parser_recovers():
    parser = P.StreamParser()
    out = parser.feed(b"\x01" * 5000 + P.encode(P.Ping(1, 2)))
    assert out == [P.Ping(1, 2)]
    assert parser.stats.oversize == 1


def test_unwrap_counters():
    assert P.unwrap(None, 5, 16) == 5
    assert P.unwrap(65534, 1, 16) == 65537
    assert P.unwrap(65537, 65535, 16) == 65535
    assert P.unwrap(2**32 - 1, 0, 32) == 2**32


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=3000), cuts=st.lists(st.integers(0, 3000), max_size=8))
def test_garbage_never_crashes_and_never_yields_a_message(data, cuts):
    parser = P.StreamParser()
    out = []
    last = 0
    for c in sorted(cuts) + [len(data)]:
        out += parser.feed(data[last:max(last, min(c, len(data)))])
        last = max(last, min(c, len(data)))
    assert out == []                       # random bytes passing length + CRC-32 + type: ~2^-32
    assert parser.stats.bytes_in == len(data)


reports = st.builds(
    P.EncoderReport,
    seq=st.integers(0, 0xFFFF), sample=st.integers(0, 2**32 - 1), mcu_time_us=st.integers(0, 2**64 - 1),
    counts=st.tuples(*[st.integers(-2**31, 2**31 - 1)] * 4),
    current_ma=st.tuples(*[st.integers(-2**15, 2**15 - 1)] * 4), status=st.integers(0, 0xFFFF))
other = st.sampled_from(EXAMPLES)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(msgs=st.lists(st.one_of(reports, other), min_size=1, max_size=25),
       faults=st.lists(st.tuples(st.sampled_from(["garbage", "flip", "drop_byte", "insert"]),
                                 st.binary(min_size=1, max_size=60), st.integers(0, 10_000)),
                       max_size=12),
       chunk=st.integers(1, 97), seed=st.integers(0, 2**16))
def test_faulty_stream_yields_exactly_the_untouched_frames(msgs, faults, chunk, seed):
    """Garbage between frames costs nothing; a damaged frame costs itself and nothing else."""
    rng = random.Random(seed)
    frames = [bytearray(P.encode(m)) for m in msgs]
    gaps = [b""] * (len(frames) + 1)        # garbage before frame i (and after the last one)
    for kind, payload, where in faults:
        i = where % len(frames)
        body = frames[i]
        if kind == "garbage":
            gaps[where % len(gaps)] += payload
            continue
        pos = rng.randrange(1, len(body) - 1)   # inside the frame, delimiters kept
        if kind == "flip":
            body[pos] ^= payload[0] or 0x01
        elif kind == "drop_byte":
            del body[pos]
        else:
            body[pos:pos] = payload
    # two flips may cancel; a zero put next to a delimiter is one more delimiter, not damage
    damaged = [bytes(f).strip(b"\x00") != P.encode(m).strip(b"\x00") for f, m in zip(frames, msgs)]
    wire = b"".join(bytes(g) + bytes(f) for g, f in zip(gaps, frames)) + gaps[-1]
    parser = P.StreamParser()
    out = []
    for k in range(0, len(wire), chunk):
        out += parser.feed(wire[k:k + chunk])
    expected = [m for m, bad in zip(msgs, damaged) if not bad]
    assert out == expected


def test_protocol_document_examples_decode():
    """Every byte dump in docs/serial-protocol.md section 6 is a valid frame of this codec."""
    import pathlib
    import re

    doc = (pathlib.Path(__file__).resolve().parents[2] / "docs" / "serial-protocol.md").read_text()
    block = doc[doc.index("## 6."):doc.index("## 7.")]
    frames, cur = [], []
    for line in (ln.strip() for ln in block.splitlines()):
        if re.fullmatch(r"([0-9a-f]{2} ?)+", line):
            cur.append(line)
        elif cur:
            frames.append(bytes.fromhex(" ".join(cur)))
            cur = []
    assert len(frames) >= 8
    for wire in frames:
        parser = P.StreamParser()
        assert len(parser.feed(wire)) == 1 and parser.stats.errors == 0, wire.hex(" ")


def _cobs_encode_per_byte(data: bytes) -> bytes:
    """The classic byte-at-a-time COBS encoder (the codec's before it worked on whole runs)."""
    out = bytearray([0])
    code_at, code = 0, 1
    for byte in data:
        if byte == 0:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
        else:
            out.append(byte)
            code += 1
            if code == 0xFF:
                out[code_at] = code
                code_at, code = len(out), 1
                out.append(0)
    out[code_at] = code
    return bytes(out)


def _cobs_decode_per_block(data: bytes) -> bytes | None:
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0 or i + code > n:
            return None
        block = data[i + 1:i + code]
        if 0 in block:
            return None
        out += block
        i += code
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def _random_payload(rng: random.Random) -> bytes:
    """Zero-heavy, zero-free, long-run (>= 254, multiples of 254) and plain random byte strings."""
    kind = rng.randrange(5)
    n = rng.choice([0, 1, 2, 253, 254, 255, 508, 509, rng.randrange(0, 1200)])
    if kind == 0:
        return bytes(rng.choice([0, 0, 0, rng.randrange(256)]) for _ in range(n))
    if kind == 1:
        return bytes(rng.randrange(1, 256) for _ in range(n))
    if kind == 2:                          # runs of chosen lengths between zeros
        runs = [bytes(rng.randrange(1, 256) for _ in range(rng.choice([0, 253, 254, 255, 300])))
                for _ in range(rng.randrange(1, 5))]
        return b"\x00".join(runs)
    if kind == 3:
        return bytes(rng.choice([0, 0xFF, 1, 0xFE]) for _ in range(n))
    return bytes(rng.randrange(256) for _ in range(n))


def test_cobs_equals_the_per_byte_reference_on_random_data():
    rng = random.Random(1234)
    for _ in range(3000):
        data = _random_payload(rng)
        wire = P.cobs_encode(data)
        assert wire == _cobs_encode_per_byte(data), data.hex()
        assert 0 not in wire and P.cobs_decode(wire) == data
        # decoding anything (valid, truncated, damaged, garbage) agrees with the reference too
        junk = bytearray(wire)
        if junk:
            junk[rng.randrange(len(junk))] = rng.choice([0, 1, 0xFF, rng.randrange(256)])
        for probe in (bytes(junk), wire[:rng.randrange(len(wire) + 1)], _random_payload(rng)):
            assert P.cobs_decode(probe) == _cobs_decode_per_block(probe), probe.hex()


def test_encode_report_is_encode_of_the_message():
    rng = random.Random(99)
    for _ in range(2000):
        args = (rng.randrange(0x10000), rng.randrange(2**32), rng.randrange(2**64),
                tuple(rng.choice([0, 1, -1, rng.randrange(-2**31, 2**31)]) for _ in range(4)),
                tuple(rng.choice([0, 150, P.CURRENT_NOT_MEASURED, rng.randrange(-2**15, 2**15)])
                      for _ in range(4)),
                rng.randrange(0x10000))
        wire = P.encode_report(*args)
        assert wire == P.encode(P.EncoderReport(*args))
        assert P.StreamParser().feed(wire) == [P.EncoderReport(*args)]
    with pytest.raises(P.ProtocolError):
        P.encode_report(0x10000, 0, 0, (0,) * 4, (0,) * 4, 0)
    with pytest.raises(P.ProtocolError):
        P.encode_report(0, 0, 0, (0,) * 3, (0,) * 4, 0)
    with pytest.raises(P.ProtocolError):
        P.encode_report(0, 0, 0, (2**31,) + (0,) * 3, (0,) * 4, 0)


class _PerDelimiterParser(P.StreamParser):
    """The parser's feed before it split whole chunks: one append/finish per delimiter."""

    def feed(self, data: bytes) -> list[P.Message]:
        out: list[P.Message] = []
        self.stats.bytes_in += len(data)
        start = 0
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                self._append(data[start:])
                return out
            self._append(data[start:end])
            self._finish(out)
            start = end + 1


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pieces=st.lists(st.one_of(st.sampled_from([P.encode(m) for m in EXAMPLES]),
                                 st.binary(max_size=80), st.just(b"\x01" * 300), st.just(b"\x00")),
                       max_size=30),
       cuts=st.lists(st.integers(0, 4000), max_size=10))
def test_parser_matches_the_per_delimiter_reference(pieces, cuts):
    wire = b"".join(pieces)
    results = []
    for parser in (P.StreamParser(), _PerDelimiterParser()):
        out, last = [], 0
        for c in sorted(min(c, len(wire)) for c in cuts) + [len(wire)]:
            out += parser.feed(wire[last:max(last, c)])
            last = max(last, c)
        results.append((out, parser.stats, bytes(parser._buf), parser._overflow))
    assert results[0] == results[1]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_with_seq_is_dataclasses_replace(msg):
    """with_seq stamps a frame counter as dataclasses.replace does: an equal, frozen, separate
    message of the same type whose bytes are the replaced message's; the original untouched."""
    import dataclasses

    want = dataclasses.replace(msg, seq=0x1234)
    got = P.with_seq(msg, 0x1234)
    assert type(got) is type(msg) and got == want and hash(got) == hash(want)
    assert P.encode(got) == P.encode(want) and msg.seq != 0x1234
    with pytest.raises(dataclasses.FrozenInstanceError):
        got.seq = 1


def test_a_burst_of_reports_is_each_reports_frame():
    """protocol.encode_reports (one compiled call) = encode_report of each report, joined: seq and
    sample wrap, negative counts, zero bytes for COBS; a field out of range is refused."""
    rng = np.random.default_rng(3)
    n = 40
    mcu = np.cumsum(rng.integers(0, 3000, n)).astype(np.int64) + (1 << 40)
    counts = rng.integers(-2**31, 2**31, (n, 4)).astype(np.int64)
    counts[::3] = 0
    cur = rng.integers(-32768, 32768, (n, 4)).astype(np.int64)
    status = rng.integers(0, 1 << 16, n).astype(np.int64)
    seq0, sample0 = 0xFFF0, 0xFFFFFFF0
    want = b"".join(P.encode_report((seq0 + i) & 0xFFFF, (sample0 + i) & 0xFFFFFFFF, int(mcu[i]),
                                    counts[i].tolist(), cur[i].tolist(), int(status[i])) for i in range(n))
    assert P.encode_reports(seq0, sample0, mcu, counts, cur, status) == want
    msgs = P.StreamParser().feed(want)
    assert [m.sample for m in msgs] == [(sample0 + i) & 0xFFFFFFFF for i in range(n)]
    counts[5, 2] = 2**31
    with pytest.raises(P.ProtocolError):
        P.encode_reports(seq0, sample0, mcu, counts, cur, status)
