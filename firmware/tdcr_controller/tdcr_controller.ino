// Reference firmware for the tendon motor controller: docs/serial-protocol.md, version 1.0.
//
// Target: Teensy 4.x (USB serial, IntervalTimer), four DC gear motors with quadrature encoders
// through H-bridges (PWM + DIR), an e-stop input. Libraries: Teensyduino core, Encoder (PJRC).
// The tests build it for the PC against firmware/host/ (software in the loop) and run the host
// driver's tests against it, as against the emulator capture/motors/fake_controller.py;
// firmware/host_test.cpp checks the codec against the document's byte dumps.
//
// Timing: a 1 kHz control interrupt latches the encoders, runs the trapezoidal profile and the
// position PD loop, and takes a report sample every 1/report_hz (timestamp = latch time). The
// main loop parses host frames, answers at once (PONG carries the time the PING arrived) and
// sends the queued samples. A late main loop sends samples late; it never drops or re-times them
// unless the sample ring overflows (then TX_OVERFLOW).

#include <Encoder.h>

#include "tdcr_protocol.h"

using namespace tdcr;

// ------------------------------------------------------------------ board configuration
static const uint8_t PWM_PIN[N_MOTORS] = {2, 3, 4, 5};
static const uint8_t DIR_PIN[N_MOTORS] = {6, 7, 8, 9};
static const uint8_t ESTOP_PIN = 22;              // active low, pull-up
static Encoder enc[N_MOTORS] = {Encoder(10, 11), Encoder(12, 14), Encoder(15, 16), Encoder(17, 18)};
static const uint32_t FIRMWARE = (0u << 16) | (2u << 8) | 0u;
static const char DEVICE_ID[8] = {'T', 'D', 'C', 'R', '0', '0', '0', '1'};
static const uint16_t MAX_REPORT_HZ = 1000;
static const uint32_t CONTROL_HZ = 1000;
static const float KP = 0.02f, KD = 0.0005f;      // PWM fraction per count, per count/s
static const uint32_t WATCHDOG_US = 1000000;
static const float FOLLOWING_ERROR_COUNTS = 400.0f;  // setpoint - encoder beyond this latches FAULT

// ------------------------------------------------------------------ state
struct Sample { uint32_t sample; uint64_t t_us; int32_t counts[N_MOTORS]; uint16_t status; };
struct Waypoint { uint64_t t_us; int32_t counts[N_MOTORS]; };

static volatile uint16_t report_hz = 0;
static volatile uint32_t sample_counter = 0;
static Sample ring[256];
static volatile uint8_t ring_head = 0, ring_tail = 0;
static volatile bool tx_overflow = false, rx_error = false;
static volatile bool estop = false, fault = false, watchdog = false, ready = false;
static volatile int8_t fault_motor = -1;          // set by the interrupt, reported by the loop
static volatile int32_t fault_error = 0;

static int32_t lim_min[N_MOTORS], lim_max[N_MOTORS];
static float max_speed = 4000.0f, max_accel = 100000.0f;     // counts/s, counts/s^2
static volatile float target[N_MOTORS], speed_cap = 4000.0f;
static float setpoint[N_MOTORS], velocity[N_MOTORS];
static Waypoint traj[256];
static volatile uint16_t traj_head = 0, traj_len = 0;
static bool traj_have_prev = false;
static Waypoint traj_prev;

static uint16_t tx_seq = 0;
static uint64_t last_rx_us = 0;
static FrameParser parser;
static IntervalTimer control_timer;

// ------------------------------------------------------------------ clock
// 64-bit microseconds: the control interrupt (1 kHz, far more often than micros() wraps every
// 71 minutes) keeps the high word; readers combine it with micros() without locking.
static volatile uint32_t t_high = 0, t_last = 0;

static void tick_clock() {                        // control interrupt only
  uint32_t m = micros();
  if (m < t_last) ++t_high;
  t_last = m;
}

static uint64_t micros64() {
  uint32_t h, l, now;
  do { h = t_high; l = t_last; now = micros(); } while (h != t_high);
  return (uint64_t(h + (now < l ? 1u : 0u)) << 32) | now;
}

// ------------------------------------------------------------------ output
static void send(uint8_t type, const uint8_t* body, size_t n) {
  uint8_t wire[MAX_WIRE];
  size_t len = build_frame(type, tx_seq++, body, n, wire);
  if (Serial.availableForWrite() < int(len)) { tx_overflow = true; return; }
  Serial.write(wire, len);
}

static void ack(uint8_t type, uint16_t seq, uint8_t code) {
  uint8_t b[4] = {type, uint8_t(seq), uint8_t(seq >> 8), code};
  send(ACK, b, 4);
}

static void event(uint8_t code, uint8_t motor, int32_t value) {
  uint8_t b[6] = {code, motor};
  put_u32(b + 2, uint32_t(value));
  send(EVENT, b, 6);
}

static uint16_t status_bits() {
  uint16_t s = 0;
  if (estop) s |= ST_ESTOP;
  if (fault) s |= ST_FAULT;
  if (watchdog) s |= ST_WATCHDOG;
  if (traj_len) s |= ST_TRAJECTORY;
  for (size_t i = 0; i < N_MOTORS; ++i) {
    if (fabsf(target[i] - setpoint[i]) > 0.5f || fabsf(velocity[i]) > 0.5f) s |= ST_MOVING;
    int32_t c = enc[i].read();
    if (c <= lim_min[i] || c >= lim_max[i]) s |= ST_AT_LIMIT;
  }
  return s;
}

// ------------------------------------------------------------------ control interrupt
static void drive(size_t i, float u) {
  if (estop || fault) u = 0;
  u = constrain(u, -1.0f, 1.0f);
  digitalWriteFast(DIR_PIN[i], u < 0);
  analogWrite(PWM_PIN[i], int(fabsf(u) * 4095));
}

static void run_trajectory(uint64_t now) {
  while (traj_len && traj[traj_head].t_us <= now) {
    traj_prev = traj[traj_head];
    traj_have_prev = true;
    traj_head = (traj_head + 1) & 0xFF;
    --traj_len;
  }
  if (!traj_have_prev) return;
  for (size_t i = 0; i < N_MOTORS; ++i) {
    if (traj_len) {
      const Waypoint& nx = traj[traj_head];
      float f = float(now - traj_prev.t_us) / float(nx.t_us - traj_prev.t_us);
      target[i] = traj_prev.counts[i] + f * (nx.counts[i] - traj_prev.counts[i]);
    } else {
      target[i] = traj_prev.counts[i];
    }
  }
  if (!traj_len) traj_have_prev = false;
}

static void control_isr() {
  static uint32_t phase = 0;                      // report_hz per tick; a sample each CONTROL_HZ
  static uint16_t phase_hz = 0;
  static int32_t last_counts[N_MOTORS];
  const float dt = 1.0f / CONTROL_HZ;
  tick_clock();
  uint64_t now = micros64();
  int32_t counts[N_MOTORS];
  for (size_t i = 0; i < N_MOTORS; ++i) counts[i] = enc[i].read();
  if (estop || fault) {
    // drivers off; the profile follows the shaft, so a CLEAR holds wherever it came to rest
    for (size_t i = 0; i < N_MOTORS; ++i) {
      target[i] = setpoint[i] = counts[i];
      velocity[i] = 0;
      last_counts[i] = counts[i];
      drive(i, 0);
    }
  } else {
    run_trajectory(now);
  }
  for (size_t i = 0; i < N_MOTORS && !estop && !fault; ++i) {
    // trapezoidal profile: velocity towards the target, bounded by speed and braking distance
    float e = target[i] - setpoint[i];
    float v_des = copysignf(fminf(speed_cap, sqrtf(2.0f * max_accel * fabsf(e))), e);
    float dv = constrain(v_des - velocity[i], -max_accel * dt, max_accel * dt);
    velocity[i] += dv;
    setpoint[i] += velocity[i] * dt;
    if (fabsf(target[i] - setpoint[i]) < 0.5f && fabsf(velocity[i]) < max_accel * dt) {
      setpoint[i] = target[i];
      velocity[i] = 0;
    }
    float meas_v = (counts[i] - last_counts[i]) / dt;
    last_counts[i] = counts[i];
    float err = setpoint[i] - counts[i];
    if (fabsf(err) > FOLLOWING_ERROR_COUNTS) {    // stalled or jammed: latch FAULT, drivers off
      fault = true;
      fault_motor = int8_t(i);
      fault_error = int32_t(err);
      traj_len = 0;
      traj_have_prev = false;
      for (size_t k = 0; k < N_MOTORS; ++k) drive(k, 0);
      break;
    }
    drive(i, KP * err + KD * (velocity[i] - meas_v));
  }
  uint16_t hz = report_hz;
  if (hz != phase_hz) { phase_hz = hz; phase = CONTROL_HZ; }   // a new rate samples at once
  if (!hz) return;
  // rates that divide 1 kHz sample at exactly 1/report_hz; others on the first control tick at
  // or after each sample instant (whole-millisecond intervals, the average rate exact; each
  // sample carries its own latch time)
  if (phase >= CONTROL_HZ) {
    phase -= CONTROL_HZ;
    uint8_t next = ring_head + 1;
    Sample& s = ring[ring_head];
    s.sample = sample_counter++;
    s.t_us = now;
    memcpy(s.counts, counts, sizeof counts);
    s.status = 0;                                 // filled when sent (needs non-ISR state)
    if (next == ring_tail) tx_overflow = true;    // ring full: the sample is lost (counter moved)
    else ring_head = next;
  }
  phase += hz;
}

// ------------------------------------------------------------------ commands
static bool within_limits(const uint8_t* p) {
  for (size_t i = 0; i < N_MOTORS; ++i) {
    int32_t c = int32_t(get_u32(p + 4 * i));
    if (c < lim_min[i] || c > lim_max[i]) return false;
  }
  return true;
}

static void hold_here() {
  noInterrupts();
  for (size_t i = 0; i < N_MOTORS; ++i) { target[i] = enc[i].read(); setpoint[i] = target[i]; velocity[i] = 0; }
  interrupts();
}

static void handle(const Frame& f, uint64_t rx_us) {
  if (f.type == PING) {
    uint8_t b[12];
    memcpy(b, f.body, 4);
    put_u64(b + 4, rx_us);
    send(PONG, b, 12);
    return;
  }
  if (f.type == HELLO) {
    if (f.body[0] != PROTOCOL_MAJOR) { ack(HELLO, f.seq, ERR_VERSION); return; }
    ready = true;
    report_hz = 0;
    uint8_t b[27] = {PROTOCOL_MAJOR, PROTOCOL_MINOR};
    put_u32(b + 2, FIRMWARE);
    b[6] = N_MOTORS;
    put_u16(b + 7, MAX_REPORT_HZ);
    put_u16(b + 9, 0);
    put_u64(b + 11, rx_us);
    memcpy(b + 19, DEVICE_ID, 8);
    send(INFO, b, 27);
    return;
  }
  if (!ready) { ack(f.type, f.seq, ERR_NOT_READY); return; }
  switch (f.type) {
    case ESTOP:
      noInterrupts(); estop = true; traj_len = 0; traj_have_prev = false; interrupts();
      hold_here();
      ack(f.type, f.seq, OK);
      return;
    case STOP:
      noInterrupts();
      traj_len = 0; traj_have_prev = false;
      for (size_t i = 0; i < N_MOTORS; ++i)
        target[i] = setpoint[i] + velocity[i] * fabsf(velocity[i]) / (2.0f * max_accel);
      interrupts();
      ack(f.type, f.seq, OK);
      return;
    case CLEAR:
      estop = fault = watchdog = false;
      hold_here();
      ack(f.type, f.seq, OK);
      return;
    case SET_RATE: {
      uint16_t hz = get_u16(f.body);
      if (hz > MAX_REPORT_HZ) { ack(f.type, f.seq, ERR_RATE); return; }
      report_hz = hz;
      ack(f.type, f.seq, OK);
      return;
    }
    case SET_LIMITS: {
      uint32_t spd = get_u32(f.body + 32), acc = get_u32(f.body + 36);
      for (size_t i = 0; i < N_MOTORS; ++i)
        if (int32_t(get_u32(f.body + 4 * i)) >= int32_t(get_u32(f.body + 16 + 4 * i))) {
          ack(f.type, f.seq, ERR_BAD_ARG); return;
        }
      if (!spd || !acc) { ack(f.type, f.seq, ERR_BAD_ARG); return; }
      for (size_t i = 0; i < N_MOTORS; ++i) {
        lim_min[i] = int32_t(get_u32(f.body + 4 * i));
        lim_max[i] = int32_t(get_u32(f.body + 16 + 4 * i));
      }
      max_speed = spd; max_accel = acc;
      ack(f.type, f.seq, OK);
      return;
    }
    default: break;
  }
  if (estop || fault) { ack(f.type, f.seq, estop ? ERR_ESTOP : ERR_FAULT); return; }
  if (f.type == MOVE) {
    if (!within_limits(f.body)) { ack(f.type, f.seq, ERR_LIMIT); return; }
    uint32_t spd = get_u32(f.body + 16);
    uint8_t code = (spd > max_speed) ? OK_CLAMPED : OK;
    noInterrupts();
    traj_len = 0; traj_have_prev = false;
    speed_cap = (spd == 0 || spd > max_speed) ? max_speed : float(spd);
    for (size_t i = 0; i < N_MOTORS; ++i) target[i] = int32_t(get_u32(f.body + 4 * i));
    interrupts();
    watchdog = false;
    ack(f.type, f.seq, code);
  } else if (f.type == TRAJECTORY) {
    uint64_t start = get_u64(f.body);
    if (!start) start = rx_us;
    uint8_t append = f.body[8], n = f.body[9];
    uint32_t prev_t = 0;
    for (uint8_t k = 0; k < n; ++k) {
      const uint8_t* p = f.body + 10 + 20 * k;
      uint32_t t = get_u32(p);
      bool order = k && t <= prev_t;
      if (order || !within_limits(p + 4)) { ack(f.type, f.seq, order ? ERR_TRAJECTORY : ERR_LIMIT); return; }
      prev_t = t;
    }
    if (append && traj_len && start + get_u32(f.body + 10) <= traj[(traj_head + traj_len - 1) & 0xFF].t_us) {
      ack(f.type, f.seq, ERR_TRAJECTORY);
      return;
    }
    noInterrupts();
    if (!append) {
      traj_len = 0;
      traj_prev.t_us = rx_us;                           // ramp from where the motors are
      for (size_t i = 0; i < N_MOTORS; ++i) traj_prev.counts[i] = int32_t(setpoint[i]);
      traj_have_prev = start + get_u32(f.body + 10) > rx_us;
    }
    bool full = traj_len + n > 256;
    if (!full) {
      for (uint8_t k = 0; k < n; ++k) {
        const uint8_t* p = f.body + 10 + 20 * k;
        Waypoint& w = traj[(traj_head + traj_len) & 0xFF];
        w.t_us = start + get_u32(p);
        for (size_t i = 0; i < N_MOTORS; ++i) w.counts[i] = int32_t(get_u32(p + 4 + 4 * i));
        ++traj_len;
      }
      speed_cap = max_speed;
    }
    interrupts();
    watchdog = false;
    ack(f.type, f.seq, full ? ERR_QUEUE_FULL : OK);
  }
}

// ------------------------------------------------------------------ setup / loop
void setup() {
  for (size_t i = 0; i < N_MOTORS; ++i) {
    pinMode(DIR_PIN[i], OUTPUT);
    analogWriteResolution(12);
    analogWriteFrequency(PWM_PIN[i], 20000);
    lim_min[i] = -5000;
    lim_max[i] = 5000;
  }
  pinMode(ESTOP_PIN, INPUT_PULLUP);
  Serial.begin(1000000);                           // the baud rate is ignored on USB
  hold_here();
  control_timer.begin(control_isr, 1000000 / CONTROL_HZ);
  event(EV_BOOT, 0xFF, 0);
}

void loop() {
  while (Serial.available()) {
    uint8_t byte = Serial.read();
    uint64_t rx_us = micros64();
    uint32_t before = parser.errors;
    parser.feed(byte, [&](const Frame& f) { last_rx_us = rx_us; handle(f, rx_us); });
    if (parser.errors != before) rx_error = true;
  }
  if (fault_motor >= 0) {
    event(EV_FOLLOWING_ERROR, uint8_t(fault_motor), fault_error);
    fault_motor = -1;
  }
  if (!estop && digitalReadFast(ESTOP_PIN) == LOW) {
    noInterrupts(); estop = true; traj_len = 0; traj_have_prev = false; interrupts();
    hold_here();
    event(EV_ESTOP_INPUT, 0xFF, 0);
  }
  if (ready && !watchdog && micros64() - last_rx_us > WATCHDOG_US) {
    watchdog = true;
    noInterrupts(); traj_len = 0; traj_have_prev = false; interrupts();
    hold_here();
    event(EV_WATCHDOG, 0xFF, 0);
  }
  while (ring_tail != ring_head) {
    Sample s = ring[ring_tail];
    uint8_t b[38];
    put_u32(b, s.sample);
    put_u64(b + 4, s.t_us);
    for (size_t i = 0; i < N_MOTORS; ++i) put_u32(b + 12 + 4 * i, uint32_t(s.counts[i]));
    for (size_t i = 0; i < N_MOTORS; ++i) put_u16(b + 28 + 2 * i, uint16_t(CURRENT_NOT_MEASURED));
    uint16_t st = status_bits();
    if (rx_error) st |= ST_RX_ERROR;
    if (tx_overflow) st |= ST_TX_OVERFLOW;
    rx_error = tx_overflow = false;
    put_u16(b + 36, st);
    send(ENCODER, b, 38);
    ring_tail = ring_tail + 1;
  }
}
