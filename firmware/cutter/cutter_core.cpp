// cutter_core.cpp - see cutter_core.h for the wire format and the rules.
//
// State machine (every path out of ARMED/CUTTING drives the gates to open at once):
//   SAFE    --ARM [session, switch armed, heartbeat live, no e-stop]--> ARMED
//   ARMED   --CUT [gates at rest open]--> CUTTING --gates reach closed--> ARMED (count + 1)
//   ARMED/CUTTING --DISARM | switch safe | heartbeat gap | HELLO | link lost--> SAFE
//   any     --e-stop pressed--> FAULT (latched)
//   FAULT   --CLEAR_FAULT [e-stop released]--> SAFE   (ARM is refused with FAULTED)
// SAFE is latched: leaving it always needs a new ARM. HELLO starts a session (only with a
// seq newer than the live session's, so a replayed HELLO is stale); commands other than
// HELLO need a session; a session with no new frame for session_timeout_ms ends.
#include "cutter_core.h"

#include <string.h>

namespace cutter {

uint16_t crc16(const uint8_t* data, size_t len, uint16_t crc) {
  for (size_t i = 0; i < len; ++i) {
    crc = static_cast<uint16_t>(crc ^ (static_cast<uint16_t>(data[i]) << 8));
    for (int b = 0; b < 8; ++b) {
      crc = (crc & 0x8000) ? static_cast<uint16_t>((crc << 1) ^ 0x1021)
                           : static_cast<uint16_t>(crc << 1);
    }
  }
  return crc;
}

size_t cobs_encode(const uint8_t* in, size_t len, uint8_t* out, size_t out_cap) {
  if (out_cap < len + len / 254 + 1) return 0;
  size_t code_at = 0;
  size_t o = 1;
  uint8_t code = 1;
  bool full = false;  // input ended on a full 254-byte block: no trailing empty block
  for (size_t i = 0; i < len; ++i) {
    full = false;
    if (in[i] == 0) {
      out[code_at] = code;
      code_at = o++;
      code = 1;
    } else {
      out[o++] = in[i];
      if (++code == 0xFF) {
        out[code_at] = code;
        code_at = o++;
        code = 1;
        full = true;
      }
    }
  }
  if (full) return code_at;
  out[code_at] = code;
  return o;
}

long cobs_decode(const uint8_t* in, size_t len, uint8_t* out, size_t out_cap) {
  size_t i = 0;
  size_t o = 0;
  while (i < len) {
    const uint8_t code = in[i++];
    if (code == 0) return -1;
    for (uint8_t k = 1; k < code; ++k) {
      if (i >= len || in[i] == 0 || o >= out_cap) return -1;
      out[o++] = in[i++];
    }
    if (code != 0xFF && i < len) {
      if (o >= out_cap) return -1;
      out[o++] = 0;
    }
  }
  return static_cast<long>(o);
}

namespace {
void put16(uint8_t* p, uint16_t v) {
  p[0] = static_cast<uint8_t>(v & 0xFF);
  p[1] = static_cast<uint8_t>(v >> 8);
}
void put32(uint8_t* p, uint32_t v) {
  for (int i = 0; i < 4; ++i) p[i] = static_cast<uint8_t>((v >> (8 * i)) & 0xFF);
}
uint16_t get16(const uint8_t* p) { return static_cast<uint16_t>(p[0] | (p[1] << 8)); }
bool is_host_type(uint8_t t) {
  return t >= static_cast<uint8_t>(MsgType::kHello) &&
         t <= static_cast<uint8_t>(MsgType::kGetStatus);
}
bool is_device_type(uint8_t t) {
  return t >= static_cast<uint8_t>(MsgType::kReady) &&
         t <= static_cast<uint8_t>(MsgType::kStatus);
}
}  // namespace

Core::Core(const Config& cfg, TxFn tx, void* tx_ctx)
    : cfg_(cfg), tx_(tx), tx_ctx_(tx_ctx), target_us_(cfg.open_us), gate_us_(cfg.open_us) {}

void Core::power_up(uint32_t now_ms, Inputs in, uint8_t reset_cause) {
  in_ = in;
  state_ = State::kSafe;
  fault_ = FaultCode::kNone;
  reason_ = DisarmReason::kPowerUp;
  reset_cause_ = reset_cause;
  // The servo's real position is unknown at power-up: assume the worst (closed) so that a
  // CUT is refused until the open move has had time to finish.
  target_us_ = cfg_.open_us;
  gate_us_ = cfg_.closed_us;
  servo_ms_ = now_ms;
  servo_rem_ = 0;
  session_ = false;
  memset(window_, 0, sizeof(window_));
  window_next_ = 0;
  heartbeat_seen_ = false;
  now_ms_ = now_ms;
  boot_ms_ = now_ms;
  status_ms_ = now_ms;
  error_nack_sent_ = false;
  rx_len_ = 0;
  rx_overflow_ = false;
  rx_errors_ = 0;
  apply_inputs(now_ms);
  status_now_ = true;
}

void Core::send_ready() {
  uint8_t body[10];
  body[0] = kFirmwareMajor;
  body[1] = kFirmwareMinor;
  body[2] = kProtocolVersion;
  body[3] = reset_cause_;
  put16(body + 4, cfg_.open_us);
  put16(body + 6, cfg_.closed_us);
  put16(body + 8, cfg_.heartbeat_timeout_ms);
  send_frame(MsgType::kReady, body, sizeof(body));
}

void Core::link_lost(uint32_t now_ms) {
  now_ms_ = now_ms;
  if (state_ == State::kArmed || state_ == State::kCutting) disarm(DisarmReason::kLinkLost);
  session_ = false;
  heartbeat_seen_ = false;
  rx_len_ = 0;
  rx_overflow_ = false;
}

void Core::on_rx(const uint8_t* data, size_t len, uint32_t now_ms) {
  now_ms_ = now_ms;
  for (size_t i = 0; i < len; ++i) {
    const uint8_t b = data[i];
    if (b != 0) {
      if (rx_len_ < sizeof(rx_buf_)) {
        rx_buf_[rx_len_++] = b;
      } else {
        rx_overflow_ = true;
      }
      continue;
    }
    // Delimiter: one frame (or garbage) ends here; the next byte starts afresh.
    if (rx_overflow_) {
      frame_error(ErrorCode::kBadLength, now_ms);
    } else if (rx_len_ > 0) {
      uint8_t payload[kMaxEncoded];
      const long n = cobs_decode(rx_buf_, rx_len_, payload, sizeof(payload));
      if (n < 0) {
        frame_error(ErrorCode::kBadCobs, now_ms);
      } else {
        handle_frame(payload, static_cast<size_t>(n), now_ms);
      }
    }
    rx_len_ = 0;
    rx_overflow_ = false;
  }
}

void Core::frame_error(ErrorCode code, uint32_t now_ms) {
  if (rx_errors_ < 0xFFFF) ++rx_errors_;
  // Rate-limited so that a flood of garbage cannot fill the transmit buffer.
  if (error_nack_sent_ && now_ms - error_nack_ms_ < cfg_.error_nack_min_gap_ms) return;
  error_nack_sent_ = true;
  error_nack_ms_ = now_ms;
  send_reply(false, kNoSeq, static_cast<uint8_t>(code), 0);
}

void Core::handle_frame(const uint8_t* p, size_t n, uint32_t now_ms) {
  if (n < kHeaderLen + kCrcLen || n > kMaxPayload) {
    frame_error(ErrorCode::kBadLength, now_ms);
    return;
  }
  const uint16_t crc = get16(p + n - kCrcLen);
  if (crc16(p, n - kCrcLen) != crc) {
    frame_error(ErrorCode::kBadCrc, now_ms);
    return;
  }
  const uint8_t version = p[0];
  const uint8_t type = p[1];
  const uint16_t seq = get16(p + 2);
  const size_t body_len = n - kHeaderLen - kCrcLen;
  if (is_device_type(type)) {
    // Our own frames echoed back (a tty in echo mode) are dropped without a reply, so an
    // echoing line cannot turn into a reply storm.
    if (rx_errors_ < 0xFFFF) ++rx_errors_;
    return;
  }
  if (version != kProtocolVersion) {
    send_reply(false, seq, static_cast<uint8_t>(ErrorCode::kBadVersion), 0);
    return;
  }
  if (!is_host_type(type)) {
    send_reply(false, seq, static_cast<uint8_t>(ErrorCode::kUnknownType), 0);
    return;
  }
  if (body_len != 0) {
    send_reply(false, seq, static_cast<uint8_t>(ErrorCode::kBadLength), 0);
    return;
  }
  execute(static_cast<MsgType>(type), seq, now_ms);
}

void Core::execute(MsgType type, uint16_t seq, uint32_t now_ms) {
  if (!session_) {
    if (type == MsgType::kHello) {
      start_session(seq, now_ms);
    } else if (type != MsgType::kHeartbeat) {
      send_reply(false, seq, static_cast<uint8_t>(ErrorCode::kNoSession), 0);
    }
    return;
  }
  // Sequence check: only seqs newer than the last accepted one run (HELLO included, so a
  // replayed HELLO cannot restart a live session). Seqs in the window of recent commands
  // get their stored reply again, flagged duplicate; older ones are stale.
  const uint16_t ahead = static_cast<uint16_t>(seq - last_seq_);
  if (ahead == 0 || ahead >= 0x8000) {
    if (type == MsgType::kHeartbeat) return;  // a replayed heartbeat proves nothing
    const Remembered* r = recall(seq);
    if (r != nullptr) {
      send_reply(r->ack, seq, r->code, kFlagDuplicate);
    } else {
      send_reply(false, seq, static_cast<uint8_t>(ErrorCode::kStale), 0);
    }
    return;
  }
  last_seq_ = seq;
  session_ms_ = now_ms;
  if (type == MsgType::kHello) {
    start_session(seq, now_ms);
    return;
  }
  if (type == MsgType::kHeartbeat) {
    heartbeat_seen_ = true;
    heartbeat_ms_ = now_ms;
    return;
  }
  uint8_t code = 0;
  const bool ok = command(type, now_ms, &code);
  remember(seq, ok, code);
  send_reply(ok, seq, code, 0);
  if (type == MsgType::kGetStatus) status_now_ = true;
  maybe_status(now_ms);
}

void Core::start_session(uint16_t seq, uint32_t now_ms) {
  // A new session always starts SAFE (FAULT stays FAULT: it needs CLEAR_FAULT).
  if (state_ == State::kArmed || state_ == State::kCutting) disarm(DisarmReason::kNewSession);
  if (state_ == State::kSafe) reason_ = DisarmReason::kNewSession;
  session_ = true;
  session_ms_ = now_ms;
  last_seq_ = seq;
  memset(window_, 0, sizeof(window_));
  window_next_ = 0;
  heartbeat_seen_ = false;
  remember(seq, true, 0);
  send_reply(true, seq, 0, 0);
  status_now_ = true;
}

bool Core::command(MsgType type, uint32_t now_ms, uint8_t* code) {
  auto fail = [code](ErrorCode e) {
    *code = static_cast<uint8_t>(e);
    return false;
  };
  switch (type) {
    case MsgType::kArm:
      if (state_ == State::kFault) return fail(ErrorCode::kFaulted);
      if (state_ == State::kCutting) return fail(ErrorCode::kBusy);
      if (!in_.switch_armed) return fail(ErrorCode::kSwitchSafe);
      if (!heartbeat_live(now_ms)) return fail(ErrorCode::kNoHeartbeat);
      if (state_ == State::kSafe) {
        state_ = State::kArmed;
        reason_ = DisarmReason::kNone;
        status_now_ = true;
      }
      return true;
    case MsgType::kDisarm:
      if (state_ == State::kArmed || state_ == State::kCutting) disarm(DisarmReason::kHost);
      target_us_ = cfg_.open_us;
      return true;
    case MsgType::kOpen:
      // Opening is the safe direction: allowed in every state; it also aborts a cut.
      if (state_ == State::kCutting) {
        state_ = State::kArmed;
        status_now_ = true;
      }
      target_us_ = cfg_.open_us;
      return true;
    case MsgType::kCut:
      if (state_ == State::kFault) return fail(ErrorCode::kFaulted);
      if (state_ == State::kSafe) return fail(ErrorCode::kNotArmed);
      if (state_ == State::kCutting) return fail(ErrorCode::kBusy);
      if (!in_.switch_armed) return fail(ErrorCode::kSwitchSafe);
      if (!heartbeat_live(now_ms)) return fail(ErrorCode::kNoHeartbeat);
      if (target_us_ != cfg_.open_us || gate_us_ != cfg_.open_us) {
        return fail(ErrorCode::kGatesNotOpen);
      }
      state_ = State::kCutting;
      target_us_ = cfg_.closed_us;
      status_now_ = true;
      return true;
    case MsgType::kClearFault:
      if (state_ != State::kFault) return true;
      if (in_.estop_pressed) return fail(ErrorCode::kEstopActive);
      state_ = State::kSafe;
      fault_ = FaultCode::kNone;
      reason_ = DisarmReason::kFaultCleared;
      status_now_ = true;
      return true;
    case MsgType::kGetStatus:
      return true;
    default:
      return fail(ErrorCode::kUnknownType);
  }
}

void Core::remember(uint16_t seq, bool ack, uint8_t code) {
  window_[window_next_] = Remembered{true, seq, ack, code};
  window_next_ = (window_next_ + 1) % kWindow;
}

const Core::Remembered* Core::recall(uint16_t seq) const {
  for (const Remembered& r : window_) {
    if (r.used && r.seq == seq) return &r;
  }
  return nullptr;
}

bool Core::heartbeat_live(uint32_t now_ms) const {
  return heartbeat_seen_ && now_ms - heartbeat_ms_ <= cfg_.heartbeat_timeout_ms;
}

void Core::disarm(DisarmReason why) {
  state_ = State::kSafe;
  reason_ = why;
  target_us_ = cfg_.open_us;
  status_now_ = true;
}

void Core::enter_fault(FaultCode f, DisarmReason why) {
  state_ = State::kFault;
  fault_ = f;
  reason_ = why;
  target_us_ = cfg_.open_us;
  status_now_ = true;
}

void Core::apply_inputs(uint32_t now_ms) {
  // A session with no new frame for session_timeout_ms is over; the next HELLO may use any
  // seq (a driver restarted on a port that does not reset the board).
  if (session_ && now_ms - session_ms_ > cfg_.session_timeout_ms) session_ = false;
  if (in_.estop_pressed && state_ != State::kFault) {
    enter_fault(FaultCode::kEstop, DisarmReason::kEstop);
  }
  const bool live = state_ == State::kArmed || state_ == State::kCutting;
  if (live && !in_.switch_armed) disarm(DisarmReason::kSwitch);
  if ((state_ == State::kArmed || state_ == State::kCutting) && !heartbeat_live(now_ms)) {
    disarm(DisarmReason::kHeartbeat);
  }
}

void Core::step_servo(uint32_t now_ms) {
  const uint32_t dt = now_ms - servo_ms_;
  servo_ms_ = now_ms;
  if (gate_us_ == target_us_) {
    servo_rem_ = 0;
    return;
  }
  // Move at slew_us_per_s, carrying the fraction so slow loops and fast loops agree.
  const uint64_t total = static_cast<uint64_t>(dt) * cfg_.slew_us_per_s + servo_rem_;
  const uint32_t step = static_cast<uint32_t>(total / 1000);
  servo_rem_ = static_cast<uint32_t>(total % 1000);
  const uint32_t dist = gate_us_ > target_us_ ? gate_us_ - target_us_ : target_us_ - gate_us_;
  if (step >= dist) {
    gate_us_ = target_us_;
    servo_rem_ = 0;
    status_now_ = true;
  } else if (gate_us_ > target_us_) {
    gate_us_ = static_cast<uint16_t>(gate_us_ - step);
  } else {
    gate_us_ = static_cast<uint16_t>(gate_us_ + step);
  }
}

void Core::tick(uint32_t now_ms, Inputs in) {
  now_ms_ = now_ms;
  if (in.switch_armed != in_.switch_armed || in.estop_pressed != in_.estop_pressed) {
    status_now_ = true;
  }
  in_ = in;
  apply_inputs(now_ms);
  step_servo(now_ms);
  if (state_ == State::kCutting && gate_us_ == cfg_.closed_us) {
    ++cut_count_;
    state_ = State::kArmed;  // gates stay closed (holding the leaf) until OPEN or disarm
    status_now_ = true;
  }
  maybe_status(now_ms);
}

void Core::maybe_status(uint32_t now_ms) {
  if (status_now_ || now_ms - status_ms_ >= cfg_.status_period_ms) {
    status_now_ = false;
    status_ms_ = now_ms;
    send_status();
  }
}

void Core::send_reply(bool ack, uint16_t ref_seq, uint8_t code, uint8_t flags) {
  uint8_t body[5];
  size_t n = 0;
  put16(body, ref_seq);
  n = 2;
  if (!ack) body[n++] = code;
  body[n++] = flags;
  body[n++] = static_cast<uint8_t>(state_);
  send_frame(ack ? MsgType::kAck : MsgType::kNack, body, n);
}

void Core::send_status() {
  uint8_t b[25];
  b[0] = static_cast<uint8_t>(state_);
  b[1] = in_.switch_armed ? 1 : 0;
  b[2] = in_.estop_pressed ? 1 : 0;
  b[3] = static_cast<uint8_t>(fault_);
  b[4] = static_cast<uint8_t>(reason_);
  put16(b + 5, gate_us_);
  put16(b + 7, target_us_);
  put32(b + 9, cut_count_);
  put16(b + 13, static_cast<uint16_t>((kFirmwareMajor << 8) | kFirmwareMinor));
  put16(b + 15, last_seq_);
  uint32_t age = heartbeat_seen_ ? now_ms_ - heartbeat_ms_ : 0xFFFF;
  if (age > 0xFFFF) age = 0xFFFF;
  put16(b + 17, static_cast<uint16_t>(age));
  put16(b + 19, rx_errors_);
  put32(b + 21, now_ms_ - boot_ms_);
  send_frame(MsgType::kStatus, b, sizeof(b));
}

void Core::send_frame(MsgType type, const uint8_t* body, size_t body_len) {
  uint8_t payload[kMaxPayload];
  if (body_len > kMaxPayload - kHeaderLen - kCrcLen) return;
  payload[0] = kProtocolVersion;
  payload[1] = static_cast<uint8_t>(type);
  put16(payload + 2, tx_seq_++);
  memcpy(payload + kHeaderLen, body, body_len);
  const size_t n = kHeaderLen + body_len;
  put16(payload + n, crc16(payload, n));
  uint8_t out[kMaxEncoded + 1];
  const size_t m = cobs_encode(payload, n + kCrcLen, out, sizeof(out) - 1);
  if (m == 0) return;
  out[m] = 0;
  tx_(out, m + 1, tx_ctx_);
}

}  // namespace cutter
