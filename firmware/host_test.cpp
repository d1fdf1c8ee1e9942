// PC check of the firmware codec against docs/serial-protocol.md (not part of CI):
//   g++ -std=c++17 -O2 -Wall -Wextra -I firmware/tdcr_controller firmware/host_test.cpp -o /tmp/t && /tmp/t
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

#include "tdcr_protocol.h"

using namespace tdcr;

static int failures = 0;
#define CHECK(c) do { if (!(c)) { std::printf("FAIL %s:%d %s\n", __FILE__, __LINE__, #c); ++failures; } } while (0)

static std::string hex(const uint8_t* p, size_t n) {
  std::string s;
  char b[4];
  for (size_t i = 0; i < n; ++i) { std::snprintf(b, sizeof b, i ? " %02x" : "%02x", p[i]); s += b; }
  return s;
}

static std::vector<uint8_t> unhex(const char* s) {
  std::vector<uint8_t> v;
  while (*s) { if (*s == ' ') { ++s; continue; } v.push_back(uint8_t(std::strtoul(std::string(s, 2).c_str(), nullptr, 16))); s += 2; }
  return v;
}

int main() {
  const uint8_t check[] = "123456789";
  CHECK(crc32(check, 9) == 0xCBF43926u);

  uint8_t wire[MAX_WIRE], body[64];
  put_u32(body, 1);
  size_t n = build_frame(PING, 5, body, 4, wire);
  CHECK(hex(wire, n) == "00 03 02 05 02 01 01 01 05 81 38 82 e2 00");

  // ENCODER seq 30, sample 0, mcu 7400000, counts (1200, -35, 0, 4), currents 150/151/149/-, MOVING
  put_u32(body, 0);
  put_u64(body + 4, 7400000);
  const int32_t counts[4] = {1200, -35, 0, 4};
  const int16_t cur[4] = {150, 151, 149, CURRENT_NOT_MEASURED};
  for (int i = 0; i < 4; ++i) put_u32(body + 12 + 4 * i, uint32_t(counts[i]));
  for (int i = 0; i < 4; ++i) put_u16(body + 28 + 2 * i, uint16_t(cur[i]));
  put_u16(body + 36, ST_MOVING);
  n = build_frame(ENCODER, 30, body, 38, wire);
  CHECK(hex(wire, n) == "00 03 90 1e 01 01 01 01 04 40 ea 70 01 01 01 01 03 b0 04 01 05 dd ff ff ff 01 01 01 02 04 "
                        "01 01 02 96 02 97 02 95 01 03 80 04 05 76 b1 51 14 00");

  // the host's MOVE of the document parses, after garbage, with its fields intact
  std::vector<uint8_t> stream = {0x13, 0x37, 0x00, 0xff, 0x01};
  for (uint8_t b : unhex("00 03 03 1a 03 e8 03 01 05 18 fc ff ff 01 01 01 01 01 01 01 03 a0 0f 01 05 7f 40 92 9c 00"))
    stream.push_back(b);
  FrameParser parser;
  int got = 0;
  for (uint8_t b : stream)
    parser.feed(b, [&](const Frame& f) {
      ++got;
      CHECK(f.type == MOVE && f.seq == 26 && f.size == 20);
      CHECK(int32_t(get_u32(f.body)) == 1000 && int32_t(get_u32(f.body + 4)) == -1000);
      CHECK(get_u32(f.body + 16) == 4000);
    });
  CHECK(got == 1 && parser.errors == 2);  // "13 37" and "ff 01": two bad runs

  // fuzz: random bytes never yield a frame; flipped frames never yield a wrong one
  srand(1);
  int bogus = 0;
  for (int k = 0; k < 200000; ++k) parser.feed(uint8_t(rand()), [&](const Frame&) { ++bogus; });
  CHECK(bogus == 0);
  for (int k = 0; k < 20000; ++k) {
    put_u32(body, uint32_t(k));
    n = build_frame(PING, uint16_t(k), body, 4, wire);
    wire[1 + rand() % (n - 2)] ^= uint8_t(1 + rand() % 255);
    for (size_t i = 0; i < n; ++i)
      parser.feed(wire[i], [&](const Frame& f) { if (!(f.type == PING && get_u32(f.body) == uint32_t(k))) ++bogus; });
  }
  CHECK(bogus == 0);
  std::printf(failures ? "%d failures\n" : "ok\n", failures);
  return failures != 0;
}
