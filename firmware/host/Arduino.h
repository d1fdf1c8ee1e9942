// The part of the Teensyduino API the sketch uses, implemented on a POSIX PC (firmware/host/sil.cpp):
// the sketch compiles unchanged and runs as a process ("software in the loop"). USB serial is the
// master side of a pseudo-terminal, IntervalTimer a POSIX timer whose signal preempts the main
// loop as the interrupt does on the MCU (noInterrupts() blocks it), the pins and encoders are
// wired to a DC motor model. See firmware/README.md.
#pragma once
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#define OUTPUT 1
#define INPUT 0
#define INPUT_PULLUP 2
#define LOW 0
#define HIGH 1

template <typename T> T constrain(T x, T lo, T hi) { return x < lo ? lo : (x > hi ? hi : x); }

uint32_t micros();
uint32_t millis();
void noInterrupts();
void interrupts();
void pinMode(uint8_t pin, uint8_t mode);
void digitalWriteFast(uint8_t pin, bool value);
int digitalReadFast(uint8_t pin);
void analogWrite(uint8_t pin, int value);
void analogWriteResolution(int bits);
void analogWriteFrequency(uint8_t pin, float hz);

// USB serial (Teensy: usb_serial_class); the baud rate is ignored as on USB.
struct HostSerial {
  void begin(long baud);
  int available();
  int read();
  int availableForWrite();
  size_t write(const uint8_t* data, size_t n);
};
extern HostSerial Serial;

// One periodic interrupt: the callback runs in a signal handler that preempts loop().
struct IntervalTimer {
  bool begin(void (*fn)(), uint32_t period_us);
};

// Arduino sketches get their prototypes from the IDE; these are the two it always has.
void setup();
void loop();
