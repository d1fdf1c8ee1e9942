// Just enough of the Teensyduino API to syntax-check the sketch on a PC (firmware/README.md).
#pragma once
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#define OUTPUT 1
#define INPUT_PULLUP 2
#define LOW 0
#define HIGH 1
template <typename T> T constrain(T x, T lo, T hi) { return x < lo ? lo : (x > hi ? hi : x); }
inline uint32_t micros() { return 0; }
inline void noInterrupts() {}
inline void interrupts() {}
inline void pinMode(uint8_t, uint8_t) {}
inline void digitalWriteFast(uint8_t, bool) {}
inline int digitalReadFast(uint8_t) { return HIGH; }
inline void analogWrite(uint8_t, int) {}
inline void analogWriteResolution(int) {}
inline void analogWriteFrequency(uint8_t, float) {}
struct SerialStub {
  void begin(long) {}
  int available() { return 0; }
  int read() { return -1; }
  int availableForWrite() { return 64; }
  size_t write(const uint8_t*, size_t n) { return n; }
};
static SerialStub Serial;
struct IntervalTimer { bool begin(void (*)(), uint32_t) { return true; } };
