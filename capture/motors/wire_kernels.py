"""Compiled kernels of the serial protocol (capture.motors.protocol calls them).

`encode_report_frames` writes the frames of a burst of encoder reports, the bytes of
protocol.encode_report for each: the struct layout "<BH" + EncoderReport.FORMAT, CRC-32/ISO-HDLC
(zlib's), COBS and the delimiters. tests/devices/test_serial_protocol.py checks it against the
one-report codec byte for byte.
"""

from __future__ import annotations

import numba as nb
import numpy as np

REPORT_TYPE = 0x90
REPORT_RAW = 45                 # decoded bytes: type u8, seq u16, body 38, crc u32
MAX_REPORT_WIRE = REPORT_RAW + 1 + 2   # COBS adds one byte (a frame < 254 bytes), two delimiters

# the decoded report's byte offsets (little-endian)
AT_TYPE, AT_SEQ, AT_SAMPLE, AT_MCU, AT_COUNTS, AT_CURRENT, AT_STATUS, AT_CRC = 0, 1, 3, 7, 15, 31, 39, 41


def _crc_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        table[i] = c
    return table


CRC_TABLE = _crc_table()


@nb.njit(cache=True)
def _put(raw, at, value, nbytes):
    for b in range(nbytes):
        raw[at + b] = (value >> (8 * b)) & 0xFF


@nb.njit("int64(int64, int64, int64[::1], int64[:, ::1], int64[:, ::1], int64[::1], uint8[::1])", cache=True)
def encode_report_frames(seq0, sample0, mcu, counts, current, status, out):
    """The wire frames of len(mcu) reports (seq, sample counting up from seq0, sample0) into
    `out` (at least MAX_REPORT_WIRE bytes a report); returns the bytes written, or -1 if a field
    does not fit its type."""
    raw = np.empty(REPORT_RAW, dtype=np.uint8)
    o = 0
    for i in range(mcu.shape[0]):
        if mcu[i] < 0 or status[i] < 0 or status[i] > 0xFFFF:
            return -1
        raw[AT_TYPE] = REPORT_TYPE
        _put(raw, AT_SEQ, (seq0 + i) & 0xFFFF, 2)
        _put(raw, AT_SAMPLE, (sample0 + i) & 0xFFFFFFFF, 4)
        _put(raw, AT_MCU, mcu[i], 8)
        for m in range(4):
            c, cur = counts[i, m], current[i, m]
            if c < -2147483648 or c > 2147483647 or cur < -32768 or cur > 32767:
                return -1
            _put(raw, AT_COUNTS + 4 * m, c & 0xFFFFFFFF, 4)
            _put(raw, AT_CURRENT + 2 * m, cur & 0xFFFF, 2)
        _put(raw, AT_STATUS, status[i], 2)
        crc = np.uint32(0xFFFFFFFF)
        for b in range(AT_CRC):
            crc = CRC_TABLE[(crc ^ raw[b]) & 0xFF] ^ (crc >> np.uint32(8))
        _put(raw, AT_CRC, np.int64(crc ^ np.uint32(0xFFFFFFFF)), 4)
        out[o] = 0                                           # delimiter, then COBS
        code_at = o + 1
        o += 2
        code = 1
        for b in range(REPORT_RAW):
            if raw[b] == 0:
                out[code_at] = code
                code_at = o
                o += 1
                code = 1
            else:
                out[o] = raw[b]
                o += 1
                code += 1
        out[code_at] = code
        out[o] = 0
        o += 1
    return o
