// cutter_core.h - protocol and state machine of the leafbot cutter firmware.
//
// Plain C++ (no Arduino headers, no heap, no exceptions): the same file is built into the
// Arduino Due sketch (cutter.ino) and into the host build (host_main.cpp) that serves the
// protocol on a pseudo-terminal. Time is passed in as milliseconds (wrap-safe uint32).
//
// Wire format (one frame):
//   COBS( payload ) 0x00
//   payload = version u8 | type u8 | seq u16 LE | body ... | crc u16 LE
//   crc     = CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0)
//             over everything before it.
// All multi-byte fields are little-endian. See services/cutter/protocol.py for the Python
// side; the two must agree byte for byte (tests/unit/test_cutter_protocol.py has golden
// frames produced by this file's encoder layout).
#ifndef LEAFBOT_CUTTER_CORE_H
#define LEAFBOT_CUTTER_CORE_H

#include <stddef.h>
#include <stdint.h>

namespace cutter {

constexpr uint8_t kProtocolVersion = 1;
constexpr uint8_t kFirmwareMajor = 1;
constexpr uint8_t kFirmwareMinor = 0;

constexpr size_t kHeaderLen = 4;    // version, type, seq
constexpr size_t kCrcLen = 2;
constexpr size_t kMaxPayload = 64;  // header + body + crc
constexpr size_t kMaxEncoded = kMaxPayload + kMaxPayload / 254 + 1;
constexpr uint16_t kNoSeq = 0xFFFF;  // ref_seq of a NACK for a frame whose seq is unreadable

enum class MsgType : uint8_t {
  // host -> device (bodies are empty)
  kHello = 0x01,       // start a new session: SAFE, sequence window reset to this seq
  kHeartbeat = 0x02,   // liveness; not acknowledged
  kArm = 0x03,
  kDisarm = 0x04,
  kOpen = 0x05,        // move the gates to the open position (the safe direction)
  kCut = 0x06,         // close the gates once; needs ARMED and gates at rest open
  kClearFault = 0x07,  // FAULT -> SAFE once the cause is gone
  kGetStatus = 0x08,   // ACK followed by an immediate STATUS
  // device -> host
  kReady = 0x80,
  kAck = 0x81,
  kNack = 0x82,
  kStatus = 0x83,
};

enum class ErrorCode : uint8_t {
  kNone = 0,
  kBadCobs = 1,      // frame-level: seq unreadable (ref_seq = kNoSeq)
  kBadCrc = 2,       // frame-level
  kBadLength = 3,    // frame-level if too short/long; with seq if the body length is wrong
  kBadVersion = 4,
  kUnknownType = 5,
  kNoSession = 6,    // no HELLO since power-up / connection
  kNotArmed = 7,
  kSwitchSafe = 8,
  kNoHeartbeat = 9,
  kFaulted = 10,
  kBusy = 11,        // a cut is in progress
  kStale = 12,       // seq older than the session's last accepted seq (reordered/replayed)
  kEstopActive = 13, // CLEAR_FAULT while the e-stop is still pressed
  kGatesNotOpen = 14 // CUT while the gates are not at rest in the open position
};

enum class State : uint8_t { kSafe = 0, kArmed = 1, kCutting = 2, kFault = 3 };

enum class FaultCode : uint8_t { kNone = 0, kEstop = 1 };

// Why the device last left ARMED/CUTTING (or why it is SAFE at all).
enum class DisarmReason : uint8_t {
  kNone = 0,        // currently armed
  kPowerUp = 1,
  kHost = 2,        // DISARM command
  kSwitch = 3,      // safe/armed switch went to safe
  kEstop = 4,
  kHeartbeat = 5,   // heartbeat gap over the timeout
  kNewSession = 6,  // HELLO
  kLinkLost = 7,    // the platform saw the link close / hang up
  kFaultCleared = 8,
};

// ACK/NACK flag bits.
constexpr uint8_t kFlagDuplicate = 0x01;  // this seq was seen before; the stored reply is repeated

struct Config {
  uint16_t open_us = 1000;     // gates open (safe) pulse width; unverified, tune per build
  uint16_t closed_us = 2000;   // gates closed (cut) pulse width; unverified
  uint16_t min_us = 900;       // servo attach() limits (FT5335M datasheet range)
  uint16_t max_us = 2100;
  // Servo speed model: 0.20 s / 60 deg at ~10 us/deg -> 3000 us/s (unverified).
  uint32_t slew_us_per_s = 3000;
  uint16_t heartbeat_timeout_ms = 300;
  uint16_t status_period_ms = 50;  // 20 Hz, plus on change
  uint16_t session_timeout_ms = 1000;  // no valid new frame for this long ends the session
  uint16_t error_nack_min_gap_ms = 5;  // rate limit for frame-level error NACKs
};

struct Inputs {
  bool switch_armed = false;
  bool estop_pressed = false;
};

// CRC-16/CCITT-FALSE.
uint16_t crc16(const uint8_t* data, size_t len, uint16_t crc = 0xFFFF);
// COBS encode: returns encoded length (no delimiter), 0 if out does not fit.
size_t cobs_encode(const uint8_t* in, size_t len, uint8_t* out, size_t out_cap);
// COBS decode: returns decoded length, or -1 on a malformed frame / overflow.
long cobs_decode(const uint8_t* in, size_t len, uint8_t* out, size_t out_cap);

// Bytes out: the platform writes them to its serial port (or drops them if it cannot).
using TxFn = void (*)(const uint8_t* data, size_t len, void* ctx);

class Core {
 public:
  Core(const Config& cfg, TxFn tx, void* tx_ctx);

  // Power-up (or, in the host build, a new open of the pty): SAFE, no session.
  void power_up(uint32_t now_ms, Inputs in, uint8_t reset_cause);
  // Send the READY frame (after the platform's text banner, if any).
  void send_ready();
  // The platform saw the link go away (hang-up): disarm at once, close the session.
  void link_lost(uint32_t now_ms);
  // Bytes received from the host.
  void on_rx(const uint8_t* data, size_t len, uint32_t now_ms);
  // Call every loop iteration (>= 1 kHz on the Due): inputs, heartbeat, servo, STATUS.
  void tick(uint32_t now_ms, Inputs in);

  // The pulse width to write to the servo now.
  uint16_t servo_command_us() const { return target_us_; }
  // Estimated gate position (pulse-width units) from the servo speed model.
  uint16_t gate_us() const { return gate_us_; }
  State state() const { return state_; }
  FaultCode fault() const { return fault_; }
  DisarmReason disarm_reason() const { return reason_; }
  uint32_t cut_count() const { return cut_count_; }
  uint16_t rx_errors() const { return rx_errors_; }
  bool has_session() const { return session_; }
  const Inputs& inputs() const { return in_; }

 private:
  struct Remembered {
    bool used;
    uint16_t seq;
    bool ack;
    uint8_t code;
  };
  static constexpr size_t kWindow = 8;

  void handle_frame(const uint8_t* p, size_t n, uint32_t now_ms);
  void frame_error(ErrorCode code, uint32_t now_ms);
  void execute(MsgType type, uint16_t seq, uint32_t now_ms);
  void start_session(uint16_t seq, uint32_t now_ms);
  bool command(MsgType type, uint32_t now_ms, uint8_t* code);
  void remember(uint16_t seq, bool ack, uint8_t code);
  const Remembered* recall(uint16_t seq) const;
  void apply_inputs(uint32_t now_ms);
  void disarm(DisarmReason why);
  void enter_fault(FaultCode f, DisarmReason why);
  void step_servo(uint32_t now_ms);
  void maybe_status(uint32_t now_ms);
  void send_reply(bool ack, uint16_t ref_seq, uint8_t code, uint8_t flags);
  void send_status();
  void send_frame(MsgType type, const uint8_t* body, size_t body_len);
  bool heartbeat_live(uint32_t now_ms) const;

  Config cfg_;
  TxFn tx_;
  void* tx_ctx_;

  Inputs in_;
  State state_ = State::kSafe;
  FaultCode fault_ = FaultCode::kNone;
  DisarmReason reason_ = DisarmReason::kPowerUp;
  uint8_t reset_cause_ = 0;

  uint16_t target_us_;
  uint16_t gate_us_;
  uint32_t servo_ms_ = 0;     // time of the last servo model step
  uint32_t servo_rem_ = 0;    // sub-microsecond remainder (us * 1000)
  uint32_t cut_count_ = 0;

  bool session_ = false;
  uint16_t last_seq_ = 0;
  uint32_t session_ms_ = 0;  // time of the last accepted (new-seq) frame
  Remembered window_[kWindow] = {};
  size_t window_next_ = 0;

  bool heartbeat_seen_ = false;
  uint32_t heartbeat_ms_ = 0;

  uint16_t tx_seq_ = 0;
  uint32_t now_ms_ = 0;
  uint32_t boot_ms_ = 0;
  uint32_t status_ms_ = 0;
  uint32_t error_nack_ms_ = 0;
  bool error_nack_sent_ = false;
  bool status_now_ = false;
  uint16_t rx_errors_ = 0;

  uint8_t rx_buf_[kMaxEncoded];
  size_t rx_len_ = 0;
  bool rx_overflow_ = false;
};

}  // namespace cutter

#endif  // LEAFBOT_CUTTER_CORE_H
