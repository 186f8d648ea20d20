// cutter.ino - leafbot cutter firmware for the Arduino Due.
//
// The protocol and the state machine live in cutter_core.h/.cpp (shared with the host
// build); this sketch only does the I/O:
//   - Serial (programming port, 2341:003d; opening it resets the board) at 115200 baud:
//     a text banner between 0x00 delimiters, then a READY frame, then COBS frames.
//   - FEETECH FT5335M servo: Servo.attach(pin, 900, 2100), writeMicroseconds().
//   - Safe/armed switch and e-stop inputs (both also cut servo power in hardware: the
//     firmware only reads and reports them; a software stop is not a safety stop).
//   - SAFE / ARMED / FAULT LEDs.
//   - The hardware watchdog: watchdogSetup() enables it, loop() resets it.
#include <Servo.h>

#include "cutter_core.h"

namespace {

// Pins (breakout board; *unverified*, match them to the wiring).
constexpr int kServoPin = 9;
constexpr int kSwitchPin = 22;  // switch to GND when ARMED (INPUT_PULLUP: LOW = armed)
constexpr int kEstopPin = 24;   // NC e-stop contact to GND (HIGH = pressed or wire broken)
constexpr int kLedSafePin = 30;
constexpr int kLedArmedPin = 31;
constexpr int kLedFaultPin = 32;

constexpr uint32_t kBaud = 115200;
constexpr uint32_t kWatchdogMs = 250;
constexpr uint32_t kArmDebounceMs = 20;  // switch must read armed this long; safe is instant

Servo g_servo;
uint16_t g_written_us = 0;
uint32_t g_switch_armed_since = 0;
bool g_switch_raw_prev = false;

void serial_tx(const uint8_t* data, size_t len, void*) {
  // Never block the loop (the watchdog would bite): a frame that does not fit is dropped.
  // STATUS repeats at 20 Hz and the host retries a command whose reply it missed.
  if (static_cast<size_t>(Serial.availableForWrite()) < len) return;
  Serial.write(data, len);
}

cutter::Config g_cfg;
cutter::Core g_core(g_cfg, serial_tx, nullptr);

cutter::Inputs read_inputs(uint32_t now) {
  cutter::Inputs in;
  const bool raw_armed = digitalRead(kSwitchPin) == LOW;
  if (raw_armed && !g_switch_raw_prev) g_switch_armed_since = now;
  g_switch_raw_prev = raw_armed;
  in.switch_armed = raw_armed && (now - g_switch_armed_since >= kArmDebounceMs);
  in.estop_pressed = digitalRead(kEstopPin) == HIGH;
  return in;
}

uint8_t reset_cause() {
  // 0 general (power-on), 1 backup, 2 watchdog, 3 software, 4 user (reset button).
  return static_cast<uint8_t>((RSTC->RSTC_SR & RSTC_SR_RSTTYP_Msk) >> RSTC_SR_RSTTYP_Pos);
}

void write_servo() {
  const uint16_t us = g_core.servo_command_us();
  if (us != g_written_us) {
    g_servo.writeMicroseconds(us);
    g_written_us = us;
  }
}

void write_leds() {
  const cutter::State s = g_core.state();
  const bool armed = s == cutter::State::kArmed || s == cutter::State::kCutting;
  digitalWrite(kLedSafePin, s == cutter::State::kSafe ? HIGH : LOW);
  digitalWrite(kLedArmedPin, armed ? HIGH : LOW);
  // FAULT blinks at 4 Hz so it reads differently from a stuck LED.
  const bool blink = (millis() / 125) % 2 == 0;
  digitalWrite(kLedFaultPin, s == cutter::State::kFault && blink ? HIGH : LOW);
}

}  // namespace

// Overrides the core's weak default (which disables the watchdog).
void watchdogSetup(void) { watchdogEnable(kWatchdogMs); }

void setup() {
  pinMode(kSwitchPin, INPUT_PULLUP);
  pinMode(kEstopPin, INPUT_PULLUP);
  pinMode(kLedSafePin, OUTPUT);
  pinMode(kLedArmedPin, OUTPUT);
  pinMode(kLedFaultPin, OUTPUT);

  const uint32_t now = millis();
  g_core.power_up(now, read_inputs(now), reset_cause());
  // Command the open (safe) position before the first pulse goes out.
  g_servo.writeMicroseconds(g_core.servo_command_us());
  g_servo.attach(kServoPin, g_cfg.min_us, g_cfg.max_us);
  write_servo();

  Serial.begin(kBaud);
  Serial.write(static_cast<uint8_t>(0));
  Serial.print("leafbot-cutter due fw ");
  Serial.print(static_cast<unsigned>(cutter::kFirmwareMajor));
  Serial.print('.');
  Serial.print(static_cast<unsigned>(cutter::kFirmwareMinor));
  Serial.print(" protocol ");
  Serial.print(static_cast<unsigned>(cutter::kProtocolVersion));
  Serial.print(" ready\r\n");
  Serial.write(static_cast<uint8_t>(0));
  g_core.send_ready();
}

void loop() {
  watchdogReset();
  const uint32_t now = millis();
  g_core.tick(now, read_inputs(now));
  uint8_t buf[64];
  size_t n = 0;
  while (Serial.available() > 0 && n < sizeof(buf)) {
    buf[n++] = static_cast<uint8_t>(Serial.read());
  }
  if (n > 0) g_core.on_rx(buf, n, now);
  write_servo();
  write_leds();
}
