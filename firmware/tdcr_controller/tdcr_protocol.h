// Wire codec of docs/serial-protocol.md (version 1.0) for the microcontroller side.
// Plain C++ with no Arduino dependency, so firmware/host_test.cpp checks it on a PC against the
// byte dumps of the protocol document. Little-endian, COBS framing, CRC-32 (zlib polynomial).
#pragma once

#include <stddef.h>
#include <stdint.h>
#include <string.h>

namespace tdcr {

constexpr uint8_t PROTOCOL_MAJOR = 1;
constexpr uint8_t PROTOCOL_MINOR = 0;
constexpr size_t N_MOTORS = 4;
constexpr size_t MAX_RAW = 250;        // type + seq + body + crc
constexpr size_t MAX_WIRE = MAX_RAW + 3;  // COBS overhead byte + two delimiters
constexpr size_t MAX_TRAJ_POINTS = 10;
constexpr int16_t CURRENT_NOT_MEASURED = -32768;

enum MsgType : uint8_t {
  HELLO = 0x01, PING = 0x02, MOVE = 0x03, TRAJECTORY = 0x04, STOP = 0x05, ESTOP = 0x06,
  CLEAR = 0x07, SET_RATE = 0x08, SET_LIMITS = 0x09,
  INFO = 0x81, PONG = 0x82, ACK = 0x83, ENCODER = 0x90, EVENT = 0x91,
};

enum AckCode : uint8_t {
  OK = 0x00, OK_CLAMPED = 0x01, ERR_BAD_LENGTH = 0x10, ERR_UNKNOWN_TYPE = 0x11,
  ERR_VERSION = 0x12, ERR_NOT_READY = 0x13, ERR_LIMIT = 0x20, ERR_RATE = 0x21,
  ERR_TRAJECTORY = 0x22, ERR_QUEUE_FULL = 0x23, ERR_BAD_ARG = 0x24, ERR_ESTOP = 0x30,
  ERR_FAULT = 0x31,
};

enum StatusBit : uint16_t {
  ST_ESTOP = 1u << 0, ST_FAULT = 1u << 1, ST_MOVING = 1u << 2, ST_AT_LIMIT = 1u << 3,
  ST_TRAJECTORY = 1u << 4, ST_RX_ERROR = 1u << 5, ST_TX_OVERFLOW = 1u << 6, ST_WATCHDOG = 1u << 7,
};

enum EventCode : uint8_t {
  EV_BOOT = 0x01, EV_LIMIT_HIT = 0x02, EV_OVERCURRENT = 0x03, EV_FOLLOWING_ERROR = 0x04,
  EV_ESTOP_INPUT = 0x05, EV_WATCHDOG = 0x06, EV_RX_ERRORS = 0x07, EV_TX_OVERFLOW = 0x08,
};

// body size per host->MCU type; -1: variable (TRAJECTORY), -2: unknown
inline int body_size(uint8_t type) {
  switch (type) {
    case HELLO: return 2;
    case PING: return 4;
    case MOVE: return 20;
    case TRAJECTORY: return -1;
    case STOP: case ESTOP: case CLEAR: return 0;
    case SET_RATE: return 2;
    case SET_LIMITS: return 40;
    default: return -2;
  }
}

// ---------------------------------------------------------------- CRC-32/ISO-HDLC
inline uint32_t crc32(const uint8_t* data, size_t n) {
  static uint32_t table[256];
  static bool ready = false;
  if (!ready) {
    for (uint32_t i = 0; i < 256; ++i) {
      uint32_t c = i;
      for (int k = 0; k < 8; ++k) c = (c & 1) ? (0xEDB88320u ^ (c >> 1)) : (c >> 1);
      table[i] = c;
    }
    ready = true;
  }
  uint32_t c = 0xFFFFFFFFu;
  for (size_t i = 0; i < n; ++i) c = table[(c ^ data[i]) & 0xFF] ^ (c >> 8);
  return c ^ 0xFFFFFFFFu;
}

// ---------------------------------------------------------------- little-endian access
inline void put_u16(uint8_t* p, uint16_t v) { p[0] = v; p[1] = v >> 8; }
inline void put_u32(uint8_t* p, uint32_t v) { for (int i = 0; i < 4; ++i) p[i] = v >> (8 * i); }
inline void put_u64(uint8_t* p, uint64_t v) { for (int i = 0; i < 8; ++i) p[i] = v >> (8 * i); }
inline uint16_t get_u16(const uint8_t* p) { return uint16_t(p[0] | (p[1] << 8)); }
inline uint32_t get_u32(const uint8_t* p) {
  return uint32_t(p[0]) | (uint32_t(p[1]) << 8) | (uint32_t(p[2]) << 16) | (uint32_t(p[3]) << 24);
}
inline uint64_t get_u64(const uint8_t* p) { return uint64_t(get_u32(p)) | (uint64_t(get_u32(p + 4)) << 32); }

// ---------------------------------------------------------------- COBS
// Encodes n bytes into out (room for n + n/254 + 1); returns the encoded length.
inline size_t cobs_encode(const uint8_t* in, size_t n, uint8_t* out) {
  size_t code_at = 0, o = 1;
  uint8_t code = 1;
  for (size_t i = 0; i < n; ++i) {
    if (in[i] == 0) {
      out[code_at] = code; code_at = o++; code = 1;
    } else {
      out[o++] = in[i];
      if (++code == 0xFF) { out[code_at] = code; code_at = o++; code = 1; }
    }
  }
  out[code_at] = code;
  return o;
}

// Decodes n bytes (no zeros) into out; returns the decoded length or -1 if malformed.
inline int cobs_decode(const uint8_t* in, size_t n, uint8_t* out) {
  size_t i = 0, o = 0;
  while (i < n) {
    uint8_t code = in[i];
    if (code == 0 || i + code > n) return -1;
    for (size_t k = 1; k < code; ++k) out[o++] = in[i + k];
    i += code;
    if (code != 0xFF && i < n) out[o++] = 0;
  }
  return int(o);
}

// ---------------------------------------------------------------- frame out
// Builds the wire bytes of one frame (delimiters included) into wire[MAX_WIRE]; returns length.
inline size_t build_frame(uint8_t type, uint16_t seq, const uint8_t* body, size_t n, uint8_t* wire) {
  uint8_t raw[MAX_RAW];
  if (n + 7 > MAX_RAW) return 0;
  raw[0] = type;
  put_u16(raw + 1, seq);
  if (n) memcpy(raw + 3, body, n);
  put_u32(raw + 3 + n, crc32(raw, 3 + n));
  wire[0] = 0;
  size_t len = cobs_encode(raw, n + 7, wire + 1);
  wire[1 + len] = 0;
  return len + 2;
}

// ---------------------------------------------------------------- frame in
struct Frame {
  uint8_t type;
  uint16_t seq;
  const uint8_t* body;
  size_t size;
};

// Feed bytes one at a time; `on_frame` gets every frame that passed COBS, CRC and the length
// table; `errors` counts the rest. Never fails on garbage: a bad run is dropped at its delimiter.
class FrameParser {
 public:
  uint32_t errors = 0;

  template <typename F>
  void feed(uint8_t byte, F&& on_frame) {
    if (byte != 0) {
      if (len_ < sizeof(buf_)) buf_[len_++] = byte; else overflow_ = true;
      return;
    }
    if (overflow_) { ++errors; reset(); return; }
    if (len_ == 0) return;  // empty frame between two delimiters
    int n = cobs_decode(buf_, len_, raw_);
    reset();
    if (n < 7) { ++errors; return; }
    uint32_t crc = get_u32(raw_ + n - 4);
    if (crc32(raw_, n - 4) != crc) { ++errors; return; }
    Frame f{raw_[0], get_u16(raw_ + 1), raw_ + 3, size_t(n - 7)};
    int want = body_size(f.type);
    if (want == -2 || (want >= 0 && size_t(want) != f.size)) { ++errors; return; }
    if (want == -1 && (f.size < 10 || f.size != 10 + 20 * size_t(f.body[9]) || f.body[9] < 1 ||
                       f.body[9] > MAX_TRAJ_POINTS)) { ++errors; return; }
    on_frame(f);
  }

  void reset() { len_ = 0; overflow_ = false; }

 private:
  uint8_t buf_[MAX_RAW + 2];
  uint8_t raw_[MAX_RAW + 2];
  size_t len_ = 0;
  bool overflow_ = false;
};

}  // namespace tdcr
