// The sketch firmware/tdcr_controller/tdcr_controller.ino run as a PC process (software in the
// loop), so the real firmware talks to the real host driver (capture/motors/serial_controller.py).
//
//   tdcr_sil --port PATH [--micros-start US] [--no-load-cps C] [--tau-s T]
//
// - USB serial: the master side of a raw pseudo-terminal; PATH is a symlink to its slave, opened
//   by the host exactly as /dev/ttyACM0 (an unplug removes it, a replug makes a new pty there).
// - IntervalTimer: a POSIX timer on CLOCK_MONOTONIC whose SIGALRM handler runs the callback, so
//   it preempts loop() at any instruction as the MCU's interrupt does; noInterrupts() blocks the
//   signal. Ticks the process missed (it was not scheduled) run back to back, as the MCU never
//   misses one.
// - micros(): the MCU clock is the timer's: ticks x period since IntervalTimer::begin, plus the
//   time since the current tick began (below one period), plus --micros-start, truncated to 32
//   bits as on the MCU (start it near 2^32 to see the sketch's 64-bit extension across a wrap).
//   It keeps CLOCK_MONOTONIC's pace, and ticks run late back to back still read their own times,
//   so samples stay on the grid and the motor model moves by one period per tick, as on the MCU.
// - Pins and encoders: the wiring table below (the sketch's pin table) connects PWM + DIR outputs
//   to a DC motor model per tendon (first-order speed response to the PWM duty) whose position
//   the Encoder objects read; the e-stop input is a switch set on the control channel.
//
// Control channel (stdin, one command a line; stdout answers): the hardware a test touches.
//   estop 1|0        press / release the e-stop input (active low)
//   jam M 1|0        motor M's shaft blocked (a jammed pulley: following error)
//   stall S          the main loop stops for S seconds (the timer interrupt goes on)
//   unplug / replug  the USB link goes away / comes back (the MCU keeps running)
//   reboot           MCU reset: the process executes itself afresh on the same pty (all firmware
//                    state and the clock restart; the motors keep their positions)
//   pos              answers "pos c0 c1 c2 c3" (the motor model's positions, counts)
// Every command is answered "ok WORD" once done. At start (and after a reboot) it prints
// "boot T0 M": micros() read M at CLOCK_MONOTONIC T0 ns and runs at its pace (the true MCU clock,
// for tests), then "port PATH".
//   quit             exit (so does the end of stdin)
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/prctl.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <string>

#include "Arduino.h"
#include "Encoder.h"

namespace {

// ------------------------------------------------------------------ the rig's wiring
constexpr int N = 4;
constexpr uint8_t PWM_PINS[N] = {2, 3, 4, 5};
constexpr uint8_t DIR_PINS[N] = {6, 7, 8, 9};
constexpr uint8_t ENC_PINS[N][2] = {{10, 11}, {12, 14}, {15, 16}, {17, 18}};
constexpr uint8_t ESTOP_PIN = 22;
constexpr int MAX_CATCHUP_TICKS = 1000;     // a second of missed timer ticks run at once, at most
constexpr size_t TX_CAPACITY = 4096;        // the USB serial transmit buffer
constexpr size_t RX_CAPACITY = 4096;

// ------------------------------------------------------------------ motor model
struct Motor {
  double pos = 0.0;          // counts
  double vel = 0.0;          // counts/s
  double offset = 0.0;       // Encoder::write
  int duty = 0;              // 0 .. 2^resolution - 1
  bool reverse = false;      // DIR pin high
  volatile bool jammed = false;
};
Motor motors[N];
double no_load_cps = 20000.0;   // counts/s at full duty
double tau_s = 0.02;            // speed time constant
int pwm_bits = 8;

void step_motors(double dt) {
  const double full = double((1 << pwm_bits) - 1);
  for (Motor& m : motors) {
    double u = (m.reverse ? -1.0 : 1.0) * m.duty / full;
    if (m.jammed) {
      m.vel = 0.0;
      continue;
    }
    m.vel += (u * no_load_cps - m.vel) * (dt / tau_s);
    m.pos += m.vel * dt;
  }
}

// ------------------------------------------------------------------ clock and interrupt
int64_t t0_ns = 0;                 // CLOCK_MONOTONIC at IntervalTimer::begin: micros() = micros_start
uint64_t micros_start = 0;
timer_t timer_id;
void (*isr)() = nullptr;
double tick_s = 0.001;
uint32_t period_us = 1000;
volatile uint64_t ticks = 0;
volatile int64_t tick_mono_ns = 0;  // when the current tick's handler began
sigset_t alarm_set;

int64_t mono_ns() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return int64_t(ts.tv_sec) * 1000000000 + ts.tv_nsec;
}

void on_alarm(int) {
  if (!isr) return;                                 // a tick left pending by a reboot's old timer
  int saved = errno;
  int over = timer_getoverrun(timer_id);
  if (over < 0) over = 0;
  if (over > MAX_CATCHUP_TICKS) over = MAX_CATCHUP_TICKS;
  for (int k = 0; k <= over; ++k) {
    tick_mono_ns = mono_ns();
    ++ticks;
    step_motors(tick_s);
    if (isr) isr();
  }
  errno = saved;
}

// ------------------------------------------------------------------ pins
volatile bool estop_pressed = false;

int motor_of_pin(const uint8_t* table, uint8_t pin) {
  for (int i = 0; i < N; ++i)
    if (table[i] == pin) return i;
  return -1;
}

[[noreturn]] void die(const char* what, int pin) {
  fprintf(stderr, "tdcr_sil: %s (pin %d is not in the wiring table of firmware/host/sil.cpp)\n", what, pin);
  _exit(3);
}

// ------------------------------------------------------------------ serial over a pty
std::string link_path;
int master_fd = -1, slave_fd = -1;
uint8_t tx_buf[TX_CAPACITY];
size_t tx_len = 0;
uint8_t rx_buf[RX_CAPACITY];
size_t rx_len = 0, rx_pos = 0;

void open_pty() {
  master_fd = posix_openpt(O_RDWR | O_NOCTTY | O_NONBLOCK);
  if (master_fd < 0 || grantpt(master_fd) || unlockpt(master_fd)) { perror("tdcr_sil: pty"); _exit(2); }
  const char* name = ptsname(master_fd);
  slave_fd = open(name, O_RDWR | O_NOCTTY);        // kept open: a host closing it is no hang-up
  if (slave_fd < 0) { perror("tdcr_sil: pty slave"); _exit(2); }
  termios t;
  tcgetattr(slave_fd, &t);
  cfmakeraw(&t);                                    // no echo, no line discipline: 0x00 and 0x0d pass
  tcsetattr(slave_fd, TCSANOW, &t);
  std::string tmp = link_path + ".tmp";
  unlink(tmp.c_str());
  if (symlink(name, tmp.c_str()) || rename(tmp.c_str(), link_path.c_str())) {
    perror("tdcr_sil: port link");
    _exit(2);
  }
  tx_len = rx_len = rx_pos = 0;
}

void close_pty() {
  unlink(link_path.c_str());
  if (master_fd >= 0) close(master_fd);
  if (slave_fd >= 0) close(slave_fd);
  master_fd = slave_fd = -1;
  tx_len = rx_len = rx_pos = 0;
}

void flush_tx() {
  if (master_fd < 0 || !tx_len) return;
  ssize_t n = ::write(master_fd, tx_buf, tx_len);
  if (n <= 0) return;                               // full (EAGAIN): the host is not reading
  memmove(tx_buf, tx_buf + n, tx_len - size_t(n));
  tx_len -= size_t(n);
}

void fill_rx() {
  if (master_fd < 0 || rx_pos < rx_len) return;
  rx_pos = rx_len = 0;
  ssize_t n = ::read(master_fd, rx_buf, sizeof rx_buf);
  if (n > 0) rx_len = size_t(n);
}

// ------------------------------------------------------------------ control channel
std::string ctl_line;
bool quit = false;

[[noreturn]] void reboot() {
  timer_delete(timer_id);                           // no tick may reach the new image's default action
  sigprocmask(SIG_BLOCK, &alarm_set, nullptr);
  double p[N];
  for (int i = 0; i < N; ++i) p[i] = motors[i].pos + motors[i].offset;
  std::string fds = std::to_string(master_fd) + "," + std::to_string(slave_fd);
  char pos[128];
  snprintf(pos, sizeof pos, "%.6f,%.6f,%.6f,%.6f", p[0], p[1], p[2], p[3]);
  const char* args[] = {"/proc/self/exe", "--port", link_path.c_str(), "--no-load-cps",
                        nullptr, "--tau-s", nullptr, "--pty-fds", fds.c_str(), "--positions", pos, nullptr};
  std::string cps = std::to_string(no_load_cps), tau = std::to_string(tau_s);
  args[4] = cps.c_str();
  args[6] = tau.c_str();
  fflush(stdout);
  execv(args[0], const_cast<char**>(args));
  perror("tdcr_sil: reboot");
  _exit(2);
}

void stall(double seconds) {
  int64_t end = mono_ns() + int64_t(seconds * 1e9);
  for (int64_t left; (left = end - mono_ns()) > 0;) {
    timespec ts{time_t(left / 1000000000), long(left % 1000000000)};
    nanosleep(&ts, nullptr);                          // the timer signal cuts it short: sleep on
  }
}

void command(const std::string& line) {
  char word[16] = {0};
  double a = 0, b = 0;
  int n = sscanf(line.c_str(), "%15s %lf %lf", word, &a, &b);
  std::string w = n >= 1 ? word : "";
  if (w == "estop" && n == 2) {
    estop_pressed = a != 0;
  } else if (w == "jam" && n == 3 && a >= 0 && a < N) {
    motors[int(a)].jammed = b != 0;
  } else if (w == "stall" && n == 2) {
    stall(a);
  } else if (w == "unplug") {
    close_pty();
  } else if (w == "replug") {
    if (master_fd < 0) open_pty();
  } else if (w == "reboot") {
    printf("ok reboot\n");
    reboot();
  } else if (w == "pos") {
    double p[N];
    sigprocmask(SIG_BLOCK, &alarm_set, nullptr);
    for (int i = 0; i < N; ++i) p[i] = motors[i].pos;
    sigprocmask(SIG_UNBLOCK, &alarm_set, nullptr);
    printf("pos %.3f %.3f %.3f %.3f\n", p[0], p[1], p[2], p[3]);
  } else if (w == "quit") {
    quit = true;
    return;
  } else if (!w.empty()) {
    printf("error unknown command: %s\n", line.c_str());
  }
  printf("ok %s\n", w.c_str());
  fflush(stdout);
}

void read_control() {
  char buf[512];
  ssize_t n = ::read(0, buf, sizeof buf);
  if (n == 0) { quit = true; return; }
  if (n < 0) return;
  for (ssize_t i = 0; i < n; ++i) {
    if (buf[i] == '\n') { command(ctl_line); ctl_line.clear(); }
    else ctl_line += buf[i];
  }
}

}  // namespace

// ------------------------------------------------------------------ the Teensyduino API
uint32_t micros() {
  sigset_t old;
  sigprocmask(SIG_BLOCK, &alarm_set, &old);         // a consistent (ticks, tick start) pair
  uint64_t k = ticks;
  int64_t since = (mono_ns() - (k ? tick_mono_ns : t0_ns)) / 1000;
  sigprocmask(SIG_SETMASK, &old, nullptr);          // as the caller had it (held in the handler)
  if (since < 0) since = 0;
  if (since >= int64_t(period_us)) since = period_us - 1;
  return uint32_t(micros_start + k * period_us + uint64_t(since));
}
uint32_t millis() { return micros() / 1000; }
void noInterrupts() { sigprocmask(SIG_BLOCK, &alarm_set, nullptr); }
void interrupts() { sigprocmask(SIG_UNBLOCK, &alarm_set, nullptr); }

void pinMode(uint8_t pin, uint8_t mode) {
  if (pin == ESTOP_PIN) { if (mode != INPUT_PULLUP) die("the e-stop input needs INPUT_PULLUP", pin); return; }
  if (motor_of_pin(DIR_PINS, pin) < 0 && motor_of_pin(PWM_PINS, pin) < 0) die("pinMode on an unwired pin", pin);
}

void digitalWriteFast(uint8_t pin, bool value) {
  int m = motor_of_pin(DIR_PINS, pin);
  if (m < 0) die("digitalWriteFast on a pin that is no DIR input", pin);
  motors[m].reverse = value;
}

int digitalReadFast(uint8_t pin) {
  if (pin != ESTOP_PIN) die("digitalReadFast on a pin that is no input", pin);
  return estop_pressed ? LOW : HIGH;
}

void analogWrite(uint8_t pin, int value) {
  int m = motor_of_pin(PWM_PINS, pin);
  if (m < 0) die("analogWrite on a pin that is no PWM input", pin);
  motors[m].duty = constrain(value, 0, (1 << pwm_bits) - 1);
}

void analogWriteResolution(int bits) { pwm_bits = constrain(bits, 1, 16); }
void analogWriteFrequency(uint8_t pin, float) {
  if (motor_of_pin(PWM_PINS, pin) < 0) die("analogWriteFrequency on a pin that is no PWM input", pin);
}

HostSerial Serial;
void HostSerial::begin(long) {}
int HostSerial::available() { fill_rx(); return int(rx_len - rx_pos); }
int HostSerial::read() { fill_rx(); return rx_pos < rx_len ? rx_buf[rx_pos++] : -1; }
int HostSerial::availableForWrite() {
  flush_tx();
  return master_fd < 0 ? int(TX_CAPACITY) : int(TX_CAPACITY - tx_len);
}
size_t HostSerial::write(const uint8_t* data, size_t n) {
  if (master_fd < 0) return n;                      // no USB host: the bytes go nowhere
  size_t room = TX_CAPACITY - tx_len;
  if (n > room) n = room;
  memcpy(tx_buf + tx_len, data, n);
  tx_len += n;
  flush_tx();
  return n;
}

bool IntervalTimer::begin(void (*fn)(), uint32_t us) {
  isr = fn;
  period_us = us;
  tick_s = period_us * 1e-6;
  t0_ns = mono_ns();
  sigevent sev;                                     // on_alarm is SIGALRM's handler (main)
  memset(&sev, 0, sizeof sev);
  sev.sigev_notify = SIGEV_SIGNAL;
  sev.sigev_signo = SIGALRM;
  if (timer_create(CLOCK_MONOTONIC, &sev, &timer_id)) { perror("tdcr_sil: timer"); _exit(2); }
  itimerspec its;
  its.it_interval = {time_t(period_us / 1000000), long(period_us % 1000000) * 1000};
  its.it_value = its.it_interval;
  return timer_settime(timer_id, 0, &its, nullptr) == 0;
}

Encoder::Encoder(uint8_t a, uint8_t b) : motor(-1) {
  for (int i = 0; i < N; ++i)
    if (ENC_PINS[i][0] == a && ENC_PINS[i][1] == b) motor = i;
  if (motor < 0) die("an Encoder on pins that are no encoder's", a);
}

int32_t Encoder::read() {
  const Motor& m = motors[motor];
  return int32_t(floor(m.pos + m.offset));          // called in the interrupt and, masked, outside
}

void Encoder::write(int32_t counts) { motors[motor].offset = counts - floor(motors[motor].pos); }

// ------------------------------------------------------------------ main
int main(int argc, char** argv) {
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    const char* v = i + 1 < argc ? argv[i + 1] : nullptr;
    if (a == "--port" && v) { link_path = v; ++i; }
    else if (a == "--micros-start" && v) { micros_start = strtoull(v, nullptr, 10); ++i; }
    else if (a == "--no-load-cps" && v) { no_load_cps = atof(v); ++i; }
    else if (a == "--tau-s" && v) { tau_s = atof(v); ++i; }
    else if (a == "--pty-fds" && v) { sscanf(v, "%d,%d", &master_fd, &slave_fd); ++i; }
    else if (a == "--positions" && v) {
      sscanf(v, "%lf,%lf,%lf,%lf", &motors[0].pos, &motors[1].pos, &motors[2].pos, &motors[3].pos);
      ++i;
    }
    else {
      fprintf(stderr, "usage: %s --port PATH [--micros-start US] [--no-load-cps C] [--tau-s T]\n", argv[0]);
      return 2;
    }
  }
  if (link_path.empty()) { fprintf(stderr, "tdcr_sil: --port PATH is required\n"); return 2; }
  prctl(PR_SET_PDEATHSIG, SIGTERM);                 // a test that dies takes its firmware along
  sigemptyset(&alarm_set);
  sigaddset(&alarm_set, SIGALRM);
  struct sigaction sa;                              // before any tick (one may be pending after a reboot)
  memset(&sa, 0, sizeof sa);
  sa.sa_handler = on_alarm;
  sa.sa_flags = SA_RESTART;
  sigaction(SIGALRM, &sa, nullptr);
  sigprocmask(SIG_UNBLOCK, &alarm_set, nullptr);
  fcntl(0, F_SETFL, fcntl(0, F_GETFL) | O_NONBLOCK);
  t0_ns = mono_ns();
  if (master_fd < 0) open_pty();
  setup();
  printf("boot %lld %llu\n", (long long)t0_ns, (unsigned long long)micros_start);
  printf("port %s\n", link_path.c_str());
  fflush(stdout);
  while (!quit) {
    loop();
    read_control();
    flush_tx();
    pollfd fds[2] = {{0, POLLIN, 0}, {master_fd, short(POLLIN | (tx_len ? POLLOUT : 0)), 0}};
    poll(fds, master_fd >= 0 ? 2 : 1, 5);           // the timer signal wakes it every tick
  }
  timer_delete(timer_id);
  close_pty();
  return 0;
}
