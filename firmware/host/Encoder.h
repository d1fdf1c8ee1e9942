// PJRC Encoder library on the PC: counts of the motor model (firmware/host/sil.cpp), wired by pins.
#pragma once
#include <stdint.h>

struct Encoder {
  Encoder(uint8_t pin_a, uint8_t pin_b);
  int32_t read();
  void write(int32_t counts);
  int motor;                    // the motor model this encoder's pins are wired to
};
