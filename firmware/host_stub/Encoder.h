#pragma once
#include <stdint.h>
struct Encoder { Encoder(uint8_t, uint8_t) {} int32_t read() { return 0; } void write(int32_t) {} };
