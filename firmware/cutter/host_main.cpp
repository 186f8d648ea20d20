// host_main.cpp - the cutter firmware core served on a pseudo-terminal (Linux, g++).
//
// Usage: cutter_host [--link PATH] [--tty-fd N] [--switch armed|safe] [--estop]
//                    [--boot-delay-ms N] [--exit-on-stdin-eof]
//
// The link: by default a new pty (posix_openpt/grantpt/unlockpt); the slave path is printed
// as "pty /dev/pts/N" and, with --link, a symlink PATH -> slave is (re)created. With
// --tty-fd N an already open tty/socket fd is served instead (no hang-up detection).
//
// Like a Due on its programming port, every new open of the slave (seen as the end of the
// master's POLLHUP) is a power-up: the core restarts SAFE and, after --boot-delay-ms, a text
// banner line (between 0x00 delimiters) and a READY frame are sent. Closing the slave is a
// link loss: the core disarms at once.
//
// Test side channel (stdin, one command a line; each is answered "ok <command>" or
// "err <why>" on stdout):
//   switch armed|safe     the safe/armed switch
//   estop on|off          the e-stop input
//   unplug                close the pty master and remove the --link symlink (USB unplug)
//   replug                a new pty and symlink; the core powers up (USB replug)
//   status                one line "status key=value ..." with the core's state
//   quit                  exit (the symlink is removed)
// Signals: SIGUSR1 toggles the switch, SIGUSR2 toggles the e-stop, SIGINT/SIGTERM quit.
// Asynchronous lines: "pty PATH", "link PATH", "connected", "disconnected",
// "event state=... reason=... cuts=N gate_us=N".
//
// arduino-cli compiles every .cpp in the sketch folder; this file is host-only.
#ifndef ARDUINO
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <string>

#include "cutter_core.h"

namespace {

volatile sig_atomic_t g_toggle_switch = 0;
volatile sig_atomic_t g_toggle_estop = 0;
volatile sig_atomic_t g_quit = 0;

void on_signal(int sig) {
  if (sig == SIGUSR1) g_toggle_switch = 1;
  if (sig == SIGUSR2) g_toggle_estop = 1;
  if (sig == SIGINT || sig == SIGTERM) g_quit = 1;
}

uint32_t now_ms() {
  static timespec t0{};
  timespec t{};
  clock_gettime(CLOCK_MONOTONIC, &t);
  if (t0.tv_sec == 0 && t0.tv_nsec == 0) t0 = t;
  const long long ms = (t.tv_sec - t0.tv_sec) * 1000LL + (t.tv_nsec - t0.tv_nsec) / 1000000LL;
  return static_cast<uint32_t>(ms);
}

const char* state_name(cutter::State s) {
  switch (s) {
    case cutter::State::kSafe: return "SAFE";
    case cutter::State::kArmed: return "ARMED";
    case cutter::State::kCutting: return "CUTTING";
    case cutter::State::kFault: return "FAULT";
  }
  return "?";
}

const char* reason_name(cutter::DisarmReason r) {
  static const char* const names[] = {"NONE",      "POWER_UP",    "HOST",
                                      "SWITCH",    "ESTOP",       "HEARTBEAT",
                                      "NEW_SESSION", "LINK_LOST", "FAULT_CLEARED"};
  const unsigned i = static_cast<unsigned>(r);
  return i < sizeof(names) / sizeof(names[0]) ? names[i] : "?";
}

struct Host {
  std::string link_path;
  int fd = -1;           // pty master (or the given tty fd)
  bool own_pty = true;
  bool connected = false;
  bool booted = false;    // banner sent for this connection
  uint32_t boot_at_ms = 0;
  uint32_t boot_delay_ms = 50;
  unsigned long tx_dropped = 0;
  cutter::Inputs in;
};

void tx(const uint8_t* data, size_t len, void* ctx) {
  Host* h = static_cast<Host*>(ctx);
  if (h->fd < 0 || !h->connected || !h->booted) return;  // nobody listening / still booting
  const ssize_t n = write(h->fd, data, len);
  if (n != static_cast<ssize_t>(len)) ++h->tx_dropped;  // the host reads too slowly
}

bool make_pty(Host* h) {
  const int m = posix_openpt(O_RDWR | O_NOCTTY | O_NONBLOCK);
  if (m < 0 || grantpt(m) != 0 || unlockpt(m) != 0) {
    perror("posix_openpt");
    if (m >= 0) close(m);
    return false;
  }
  const char* slave = ptsname(m);
  if (slave == nullptr) {
    close(m);
    return false;
  }
  // Raw mode on the slave before anyone opens it: no echo, no line editing, 8 bits. One
  // open/close also puts the master into its "no slave" (POLLHUP) state.
  const int s = open(slave, O_RDWR | O_NOCTTY);
  if (s >= 0) {
    termios t{};
    if (tcgetattr(s, &t) == 0) {
      cfmakeraw(&t);
      tcsetattr(s, TCSANOW, &t);
    }
    close(s);
  }
  h->fd = m;
  h->connected = false;
  printf("pty %s\n", slave);
  if (!h->link_path.empty()) {
    const std::string tmp = h->link_path + ".tmp";
    unlink(tmp.c_str());
    if (symlink(slave, tmp.c_str()) != 0 || rename(tmp.c_str(), h->link_path.c_str()) != 0) {
      perror("symlink");
      return false;
    }
    printf("link %s\n", h->link_path.c_str());
  }
  return true;
}

void drop_pty(Host* h) {
  if (h->fd >= 0) close(h->fd);
  h->fd = -1;
  h->connected = false;
  if (!h->link_path.empty()) unlink(h->link_path.c_str());
}

bool slave_open(const Host& h) {
  if (h.fd < 0) return false;
  if (!h.own_pty) return true;
  pollfd p{h.fd, POLLIN, 0};
  if (poll(&p, 1, 0) < 0) return h.connected;
  return (p.revents & POLLHUP) == 0;
}

void print_status(const Host& h, const cutter::Core& c) {
  printf("status state=%s switch=%s estop=%s fault=%u reason=%s gate_us=%u target_us=%u "
         "cuts=%lu connected=%d session=%d rx_errors=%u tx_dropped=%lu\n",
         state_name(c.state()), h.in.switch_armed ? "armed" : "safe",
         h.in.estop_pressed ? "on" : "off", static_cast<unsigned>(c.fault()),
         reason_name(c.disarm_reason()), c.gate_us(), c.servo_command_us(),
         static_cast<unsigned long>(c.cut_count()), h.connected ? 1 : 0,
         c.has_session() ? 1 : 0, c.rx_errors(), h.tx_dropped);
}

// Returns false to quit.
bool command(Host* h, cutter::Core* c, const std::string& line, uint32_t t) {
  if (line == "switch armed" || line == "switch safe") {
    h->in.switch_armed = line == "switch armed";
  } else if (line == "estop on" || line == "estop off") {
    h->in.estop_pressed = line == "estop on";
  } else if (line == "unplug") {
    if (h->fd >= 0) {
      drop_pty(h);
      c->link_lost(t);
      printf("disconnected\n");
    }
  } else if (line == "replug") {
    if (h->fd < 0 && !make_pty(h)) {
      printf("err replug failed\n");
      return true;
    }
    c->power_up(t, h->in, 0);
  } else if (line == "status") {
    print_status(*h, *c);
    return true;
  } else if (line == "quit") {
    printf("ok quit\n");
    return false;
  } else if (line.empty()) {
    return true;
  } else {
    printf("err unknown command: %s\n", line.c_str());
    return true;
  }
  c->tick(t, h->in);  // apply at once, so "ok" means the core has seen it
  printf("ok %s\n", line.c_str());
  return true;
}

int usage() {
  fprintf(stderr,
          "usage: cutter_host [--link PATH] [--tty-fd N] [--switch armed|safe] [--estop]\n"
          "                   [--boot-delay-ms N] [--exit-on-stdin-eof]\n");
  return 2;
}

}  // namespace

int main(int argc, char** argv) {
  setvbuf(stdout, nullptr, _IOLBF, 0);
  Host h;
  bool exit_on_eof = false;
  int tty_fd = -1;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    const bool has_value = i + 1 < argc;
    if (a == "--link" && has_value) {
      h.link_path = argv[++i];
    } else if (a == "--tty-fd" && has_value) {
      tty_fd = atoi(argv[++i]);
    } else if (a == "--switch" && has_value) {
      const std::string v = argv[++i];
      if (v != "armed" && v != "safe") return usage();
      h.in.switch_armed = v == "armed";
    } else if (a == "--estop") {
      h.in.estop_pressed = true;
    } else if (a == "--boot-delay-ms" && has_value) {
      h.boot_delay_ms = static_cast<uint32_t>(atoi(argv[++i]));
    } else if (a == "--exit-on-stdin-eof") {
      exit_on_eof = true;
    } else {
      return usage();
    }
  }

  struct sigaction sa {};
  sa.sa_handler = on_signal;
  sigemptyset(&sa.sa_mask);
  sigaction(SIGUSR1, &sa, nullptr);
  sigaction(SIGUSR2, &sa, nullptr);
  sigaction(SIGINT, &sa, nullptr);
  sigaction(SIGTERM, &sa, nullptr);
  signal(SIGPIPE, SIG_IGN);

  cutter::Config cfg;
  cutter::Core core(cfg, tx, &h);
  uint32_t t = now_ms();
  core.power_up(t, h.in, 0);

  if (tty_fd >= 0) {
    h.fd = tty_fd;
    h.own_pty = false;
    fcntl(h.fd, F_SETFL, fcntl(h.fd, F_GETFL) | O_NONBLOCK);
  } else if (!make_pty(&h)) {
    return 1;
  }

  bool stdin_open = true;
  std::string line;
  cutter::State last_state = core.state();
  cutter::DisarmReason last_reason = core.disarm_reason();
  uint32_t last_cuts = core.cut_count();
  bool running = true;

  while (running && !g_quit) {
    t = now_ms();
    // Link: a new open of the slave powers the core up; a close is a link loss.
    const bool open_now = slave_open(h);
    if (open_now && !h.connected) {
      h.connected = true;
      h.booted = false;
      h.boot_at_ms = t + h.boot_delay_ms;
      core.power_up(t, h.in, 0);
      printf("connected\n");
    } else if (!open_now && h.connected) {
      h.connected = false;
      core.link_lost(t);
      printf("disconnected\n");
    }
    if (h.connected && !h.booted && static_cast<int32_t>(t - h.boot_at_ms) >= 0) {
      h.booted = true;
      char banner[80];
      const int n = snprintf(banner, sizeof(banner),
                             "%cleafbot-cutter host fw %u.%u protocol %u ready\r\n%c", 0,
                             cutter::kFirmwareMajor, cutter::kFirmwareMinor,
                             cutter::kProtocolVersion, 0);
      tx(reinterpret_cast<const uint8_t*>(banner), static_cast<size_t>(n), &h);
      core.send_ready();
    }

    if (g_toggle_switch) {
      g_toggle_switch = 0;
      h.in.switch_armed = !h.in.switch_armed;
    }
    if (g_toggle_estop) {
      g_toggle_estop = 0;
      h.in.estop_pressed = !h.in.estop_pressed;
    }

    pollfd fds[2];
    nfds_t nf = 0;
    int link_i = -1;
    int stdin_i = -1;
    if (h.connected) {
      link_i = static_cast<int>(nf);
      fds[nf++] = pollfd{h.fd, POLLIN, 0};
    }
    if (stdin_open) {
      stdin_i = static_cast<int>(nf);
      fds[nf++] = pollfd{STDIN_FILENO, POLLIN, 0};
    }
    const int r = poll(fds, nf, 1);
    t = now_ms();
    if (r > 0 && link_i >= 0 && (fds[link_i].revents & POLLIN)) {
      uint8_t buf[512];
      const ssize_t n = read(h.fd, buf, sizeof(buf));
      if (n > 0 && h.booted) {
        core.tick(t, h.in);
        core.on_rx(buf, static_cast<size_t>(n), t);
      } else if (n == 0 && !h.own_pty) {
        core.link_lost(t);
        running = false;
      }
    }
    if (r > 0 && stdin_i >= 0 && (fds[stdin_i].revents & (POLLIN | POLLHUP))) {
      char buf[256];
      const ssize_t n = read(STDIN_FILENO, buf, sizeof(buf));
      if (n <= 0) {
        stdin_open = false;
        if (exit_on_eof) running = false;
      } else {
        for (ssize_t i = 0; i < n && running; ++i) {
          if (buf[i] == '\n') {
            running = command(&h, &core, line, now_ms());
            line.clear();
          } else if (buf[i] != '\r' && line.size() < 200) {
            line += buf[i];
          }
        }
      }
    }
    core.tick(now_ms(), h.in);

    if (core.state() != last_state || core.disarm_reason() != last_reason ||
        core.cut_count() != last_cuts) {
      last_state = core.state();
      last_reason = core.disarm_reason();
      last_cuts = core.cut_count();
      printf("event state=%s reason=%s cuts=%lu gate_us=%u\n", state_name(last_state),
             reason_name(last_reason), static_cast<unsigned long>(last_cuts), core.gate_us());
    }
  }
  core.link_lost(now_ms());
  if (h.own_pty) drop_pty(&h);
  return 0;
}

#endif  // ARDUINO
