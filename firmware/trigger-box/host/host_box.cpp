// The trigger-box firmware's protocol core (../box_core.h) on a PC, for the conformance tests.
//
// Speaks the protocol on stdin/stdout (the tests hand it the master side of a pseudo-terminal), with
// CLOCK_MONOTONIC in microseconds as the box clock and a polled loop standing in for the timer interrupt: pulse
// reports and command handling are the firmware's own code; edge timing is not (that is the board's job).
//
//   g++ -std=c++11 -O2 -Wall -Wextra -Werror -o host_box host/host_box.cpp
//   ./host_box [box_clock_offset_us]
//
// Exits when its input reaches end of file or fails (the pty went away).

#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdlib.h>
#include <time.h>
#include <unistd.h>

#include "../box_core.h"

namespace {

volatile sig_atomic_t g_quit = 0;

void on_signal(int) { g_quit = 1; }

class HostPlatform : public rigcap::Platform {
 public:
  explicit HostPlatform(uint64_t offset_us) : armed(false), next_rise_us(0), index(0), offset_us_(offset_us) {}

  bool armed;
  uint64_t next_rise_us;
  uint32_t index;

  uint64_t now_us() override {
    timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return offset_us_ + static_cast<uint64_t>(ts.tv_sec) * 1000000ULL + static_cast<uint64_t>(ts.tv_nsec) / 1000;
  }
  void arm(uint64_t start_us) override {
    armed = true;
    next_rise_us = start_us;
    index = 0;
  }
  void disarm() override { armed = false; }
  bool host_connected() override { return true; }
  bool can_write(size_t) override { return true; }
  void write(const char* s, size_t n) override {
    while (n > 0) {
      ssize_t w = ::write(1, s, n);
      if (w < 0) {
        if (errno == EINTR) continue;
        return;  // EAGAIN (the host is not reading) or the pty is gone: the line is lost
      }
      s += w;
      n -= static_cast<size_t>(w);
    }
  }
  const char* serial_number() override { return "HOST000000000001"; }

 private:
  uint64_t offset_us_;
};

}  // namespace

int main(int argc, char** argv) {
  uint64_t offset_us = argc > 1 ? strtoull(argv[1], nullptr, 10) : 0;
  signal(SIGTERM, on_signal);
  signal(SIGINT, on_signal);
  fcntl(1, F_SETFL, fcntl(1, F_GETFL) | O_NONBLOCK);
  HostPlatform pf(offset_us);
  rigcap::BoxCore box(pf);
  char buf[256];
  while (!g_quit) {
    uint64_t now = pf.now_us();
    while (pf.armed && now >= pf.next_rise_us) {  // the "timer interrupt"
      box.on_pulse(pf.index, pf.next_rise_us);
      ++pf.index;
      pf.next_rise_us = rigcap::pulse_time_us(box.start_us, box.period_ns, pf.index);
    }
    box.drain();
    uint64_t wait_us = 50000;
    if (pf.armed && pf.next_rise_us - now < wait_us) wait_us = pf.next_rise_us - now;
    timespec timeout = {static_cast<time_t>(wait_us / 1000000), static_cast<long>((wait_us % 1000000) * 1000)};
    pollfd pfd = {0, POLLIN, 0};
    int r = ppoll(&pfd, 1, &timeout, nullptr);
    if (r < 0) {
      if (errno == EINTR) continue;
      return 1;
    }
    if (r == 0) continue;
    if (pfd.revents & (POLLHUP | POLLERR | POLLNVAL)) return 0;
    ssize_t n = read(0, buf, sizeof(buf));
    if (n == 0) return 0;
    if (n < 0) {
      if (errno == EAGAIN || errno == EINTR) continue;
      return 0;  // EIO: the other side of the pty is gone
    }
    for (ssize_t i = 0; i < n; ++i) box.feed(buf[i]);
  }
  return 0;
}
