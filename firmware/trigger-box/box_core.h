// rigcap trigger box: the protocol (v1) and the box's state, independent of the board.
//
// docs/trigger-box.md is the normative description; rig/sync/protocol.py and rig/sync/emulator.py implement the
// same rules in Python. This header has no Arduino or pico-sdk dependency: trigger-box.ino supplies a Platform
// for the Raspberry Pi Pico (hardware timer, GPIO, USB CDC), host/host_box.cpp one for a PC, so the conformance
// tests in tests/rig/sync/test_triggerbox.py run against this very code.
//
// Concurrency: on the board, on_pulse() runs in the timer interrupt and everything else in loop(). Settings
// (start_us, period_ns, width_us) only change while the pulse train is stopped; the report queue is a
// single-producer (interrupt) single-consumer (loop) ring whose indices are 32-bit (atomic on Cortex-M0+).
// No heap, no STL, C++11.

#pragma once

#include <stddef.h>
#include <stdint.h>
#include <string.h>

namespace rigcap {

static const char* const kModel = "rigcap-trigger-box";
static const char* const kFirmwareVersion = "1.0.0";
static const uint32_t kProtoMin = 1;
static const uint32_t kProtoMax = 1;

static const uint64_t kMinRateUhz = 100000ULL;     // 0.1 Hz
static const uint64_t kMaxRateUhz = 500000000ULL;  // 500 Hz
static const uint64_t kMinWidthUs = 10;
static const uint64_t kMaxWidthUs = 10000;
static const uint64_t kDefaultRateUhz = 30000000ULL;
static const uint64_t kDefaultWidthUs = 1000;
static const uint64_t kStartLeadUs = 2000;
static const uint64_t kMinStartAheadUs = 1000;
static const uint64_t kMaxStartAheadUs = 60000000ULL;
static const size_t kMaxRequestChars = 80;
static const uint32_t kMaxSeq = 65535;
static const uint32_t kQueueSize = 64;  // pulse reports waiting to be written (power of two)
static const int kMaxTokens = 6;

inline uint64_t period_ns_for_rate(uint64_t rate_uhz) {
  return (1000000000000000ULL + rate_uhz / 2) / rate_uhz;
}
inline uint64_t rate_uhz_for_period(uint64_t period_ns) {
  return (1000000000000000ULL + period_ns / 2) / period_ns;
}
// Box time of pulse k of a run: start + floor(k * period_ns / 1000). k * period_ns is the run's elapsed
// nanoseconds, which stays below 2^64 for 584 years.
inline uint64_t pulse_time_us(uint64_t start_us, uint64_t period_ns, uint64_t k) {
  return start_us + (k * period_ns) / 1000ULL;
}

// What the board provides.
class Platform {
 public:
  virtual ~Platform() {}
  virtual uint64_t now_us() = 0;                // the free-running box clock (never wraps, never adjusted)
  virtual void arm(uint64_t start_us) = 0;      // first edge at start_us; then call BoxCore::on_pulse per edge
  virtual void disarm() = 0;                    // on return no further edge rises and the output is low
  virtual bool host_connected() = 0;            // a host has the port open (USB CDC: DTR asserted)
  virtual bool can_write(size_t n) = 0;         // n bytes can be written now without blocking
  virtual void write(const char* s, size_t n) = 0;
  virtual const char* serial_number() = 0;      // no spaces
};

class BoxCore {
 public:
  explicit BoxCore(Platform& platform)
      : start_us(0), period_ns(period_ns_for_rate(kDefaultRateUhz)), width_us(kDefaultWidthUs),
        emitted(0), lost_total(0), late(0), pf_(platform), rate_uhz_(kDefaultRateUhz), running_(false),
        protocol_(kProtoMin), has_seq_(false), seq_(0), head_(0), tail_(0), lost_reported_(0), len_(0), overlong_(false), n_(0) {}

  // The run's schedule, read by the interrupt while running.
  volatile uint64_t start_us;
  uint64_t period_ns;
  uint64_t width_us;
  volatile uint32_t emitted;     // pulses of the current (or last) run that have risen
  volatile uint32_t lost_total;  // reports dropped because the queue was full
  volatile uint32_t late;        // edges the board could not place on time (it counts them)

  bool running() const { return running_; }

  // Interrupt side: pulse `index` rose at box time `t_us`.
  void on_pulse(uint32_t index, uint64_t t_us) {
    uint32_t h = head_;
    if (h - tail_ >= kQueueSize) {
      lost_total = lost_total + 1;
    } else {
      q_[h % kQueueSize].index = index;
      q_[h % kQueueSize].t_us = t_us;
      __atomic_signal_fence(__ATOMIC_SEQ_CST);
      head_ = h + 1;
    }
    emitted = index + 1;
  }

  // Loop side: one received byte.
  void feed(char c) {
    if (c == '\n') {
      if (overlong_) {
        overlong_ = false;
        len_ = 0;
        drain();
        begin(false, 0);
        error("LINE_TOO_LONG", "request longer than 80 characters");
        return;
      }
      handle_line(line_, len_);
      len_ = 0;
      return;
    }
    if (overlong_) return;
    if (len_ >= sizeof(line_)) {
      overlong_ = true;
      return;
    }
    line_[len_++] = c;
  }

  // Loop side: write the queued pulse reports (and an EV OVERRUN before them if some were lost).
  void drain() {
    while (tail_ != head_) {
      if (!pf_.host_connected()) {  // nobody listens: reports go nowhere, that is not an overrun
        tail_ = head_;
        lost_reported_ = lost_total;
        return;
      }
      uint32_t lost = lost_total - lost_reported_;
      if (lost != 0) {
        begin(false, 0);
        put("EV OVERRUN ");
        put_u64(lost);
        if (!send_if_room()) return;
        lost_reported_ += lost;
      }
      const Entry& e = q_[tail_ % kQueueSize];
      begin(false, 0);
      put("P ");
      put_u64(e.index);
      put(" ");
      put_u64(e.t_us);
      if (!send_if_room()) return;
      tail_ = tail_ + 1;
    }
  }

 private:
  struct Entry {
    uint32_t index;
    uint64_t t_us;
  };
  struct Token {
    const char* s;
    size_t n;
  };

  Platform& pf_;
  uint64_t rate_uhz_;
  bool running_;
  uint32_t protocol_;
  bool has_seq_;
  uint32_t seq_;
  Entry q_[kQueueSize];
  volatile uint32_t head_;
  volatile uint32_t tail_;
  uint32_t lost_reported_;
  char line_[kMaxRequestChars + 2];  // + a CR
  size_t len_;
  bool overlong_;
  char out_[200];
  size_t n_;

  // --- output ----------------------------------------------------------------------------------------------

  void begin(bool has_seq, uint32_t seq) {
    n_ = 0;
    if (has_seq) {
      put("#");
      put_u64(seq);
      put(" ");
    }
  }
  void put(const char* s) {
    while (*s && n_ < sizeof(out_) - 1) out_[n_++] = *s++;
  }
  void put_u64(uint64_t v) {
    char tmp[21];
    int i = 0;
    do {
      tmp[i++] = static_cast<char>('0' + v % 10);
      v /= 10;
    } while (v != 0);
    while (i > 0 && n_ < sizeof(out_) - 1) out_[n_++] = tmp[--i];
  }
  void put_rate(uint64_t uhz) {
    put_u64(uhz / 1000000ULL);
    put(".");
    uint64_t frac = uhz % 1000000ULL;
    for (uint64_t d = 100000ULL; d > 0; d /= 10) {
      char c[2] = {static_cast<char>('0' + (frac / d) % 10), 0};
      put(c);
    }
  }
  void send() {
    out_[n_++] = '\n';
    pf_.write(out_, n_);
  }
  bool send_if_room() {
    if (!pf_.can_write(n_ + 1)) return false;
    send();
    return true;
  }
  void error(const char* code, const char* message) {
    put("ERR ");
    put(code);
    put(" ");
    put(message);
    send();
  }

  // --- input -----------------------------------------------------------------------------------------------

  static bool is_digit(char c) { return c >= '0' && c <= '9'; }
  static char upper(char c) { return (c >= 'a' && c <= 'z') ? static_cast<char>(c - 'a' + 'A') : c; }
  static bool word_is(const Token& t, const char* w) {
    size_t n = strlen(w);
    if (t.n != n) return false;
    for (size_t i = 0; i < n; ++i)
      if (upper(t.s[i]) != w[i]) return false;
    return true;
  }
  // 1 to 20 digits, value below 2^64.
  static bool parse_u64(const Token& t, uint64_t* out) {
    if (t.n < 1 || t.n > 20) return false;
    uint64_t v = 0;
    for (size_t i = 0; i < t.n; ++i) {
      if (!is_digit(t.s[i])) return false;
      uint64_t d = static_cast<uint64_t>(t.s[i] - '0');
      if (v > (UINT64_MAX - d) / 10) return false;
      v = v * 10 + d;
    }
    *out = v;
    return true;
  }
  // 1 to 4 integer digits, optionally '.' and up to 6 fractional digits; micro-hertz.
  static bool parse_rate(const Token& t, uint64_t* out) {
    size_t i = 0;
    uint64_t whole = 0;
    while (i < t.n && is_digit(t.s[i])) whole = whole * 10 + static_cast<uint64_t>(t.s[i++] - '0');
    if (i < 1 || i > 4) return false;
    uint64_t frac = 0;
    size_t fd = 0;
    if (i < t.n) {
      if (t.s[i++] != '.') return false;
      while (i < t.n && is_digit(t.s[i]) && fd < 6) {
        frac = frac * 10 + static_cast<uint64_t>(t.s[i++] - '0');
        ++fd;
      }
      if (i != t.n) return false;
    }
    for (; fd < 6; ++fd) frac *= 10;
    *out = whole * 1000000ULL + frac;
    return true;
  }

  void handle_line(char* line, size_t len) {
    drain();  // every report of a pulse that has risen goes out before any reply
    if (len > 0 && line[len - 1] == '\r') --len;
    if (len > kMaxRequestChars) {
      begin(false, 0);
      error("LINE_TOO_LONG", "request longer than 80 characters");
      return;
    }
    for (size_t i = 0; i < len; ++i) {
      unsigned char c = static_cast<unsigned char>(line[i]);
      if (!((c >= 0x20 && c <= 0x7e) || c == '\t')) {
        begin(false, 0);
        error("BAD_LINE", "request has non-ASCII or control characters");
        return;
      }
    }
    Token tok[kMaxTokens];
    int ntok = 0;
    for (size_t i = 0; i < len;) {
      while (i < len && (line[i] == ' ' || line[i] == '\t')) ++i;
      if (i >= len) break;
      size_t j = i;
      while (j < len && line[j] != ' ' && line[j] != '\t') ++j;
      if (ntok < kMaxTokens) {
        tok[ntok].s = line + i;
        tok[ntok].n = j - i;
      }
      ++ntok;
      i = j;
    }
    if (ntok == 0) return;  // blank lines are ignored
    bool has_seq = false;
    uint32_t seq = 0;
    int first = 0;
    if (tok[0].s[0] == '#') {
      Token digits = {tok[0].s + 1, tok[0].n - 1};
      uint64_t v = 0;
      if (digits.n < 1 || digits.n > 5 || !parse_u64(digits, &v) || v > kMaxSeq) {
        begin(false, 0);
        error("BAD_LINE", "sequence must be #0..#65535");
        return;
      }
      has_seq = true;
      seq = static_cast<uint32_t>(v);
      first = 1;
      if (ntok == 1) {
        begin(true, seq);
        error("BAD_LINE", "sequence number without a command");
        return;
      }
    }
    has_seq_ = has_seq;
    seq_ = seq;
    command(tok + first, ntok - first);
  }

  bool nargs(int nargs, int want) {
    if (nargs == want) return true;
    error("BAD_ARGUMENT", "wrong number of arguments");
    return false;
  }

  // tok[0] is the command word; ntok - 1 counts the arguments after it (tok holds the first few, enough for
  // every command).
  void command(const Token* tok, int ntok) {
    const Token& w = tok[0];
    int nargs_ = ntok - 1;
    begin(has_seq_, seq_);
    uint64_t now = pf_.now_us();
    uint64_t v = 0;
    if (word_is(w, "ID?")) {
      if (!nargs(nargs_, 0)) return;
      put("ID ");
      put(kModel);
      put(" ");
      put(kFirmwareVersion);
      put(" ");
      put(pf_.serial_number());
      send();
    } else if (word_is(w, "PROTO?")) {
      if (!nargs(nargs_, 0)) return;
      proto_reply();
    } else if (word_is(w, "PROTO")) {
      if (!nargs(nargs_, 1)) return;
      if (!parse_u64(tok[1], &v)) return error("BAD_ARGUMENT", "protocol version must be an unsigned integer");
      if (running_) return error("BUSY", "stop the pulse train before changing protocol");
      if (v < kProtoMin || v > kProtoMax) return error("UNSUPPORTED_VERSION", "protocol not spoken; see PROTO?");
      protocol_ = static_cast<uint32_t>(v);
      proto_reply();
    } else if (word_is(w, "RATE")) {
      if (!nargs(nargs_, 1)) return;
      if (!parse_rate(tok[1], &v)) return error("BAD_ARGUMENT", "rate must be decimal Hz, at most 6 decimals");
      if (running_) return error("BUSY", "stop the pulse train before changing the rate");
      if (v < kMinRateUhz || v > kMaxRateUhz) return error("OUT_OF_RANGE", "rate outside 0.1..500 Hz");
      uint64_t period = period_ns_for_rate(v);
      if (2 * width_us * 1000 > period) return error("OUT_OF_RANGE", "pulse width exceeds half the period");
      period_ns = period;
      rate_uhz_ = rate_uhz_for_period(period);
      put("RATE ");
      put_rate(rate_uhz_);
      put(" ");
      put_u64(period_ns);
      send();
    } else if (word_is(w, "WIDTH")) {
      if (!nargs(nargs_, 1)) return;
      if (!parse_u64(tok[1], &v)) return error("BAD_ARGUMENT", "pulse width must be an unsigned integer");
      if (running_) return error("BUSY", "stop the pulse train before changing the width");
      if (v < kMinWidthUs || v > kMaxWidthUs || 2 * v * 1000 > period_ns)
        return error("OUT_OF_RANGE", "width outside 10..10000 us or above half the period");
      width_us = v;
      put("WIDTH ");
      put_u64(width_us);
      send();
    } else if (word_is(w, "START")) {
      uint64_t at = now + kStartLeadUs;
      if (nargs_ == 2 && word_is(tok[1], "AT")) {
        if (!parse_u64(tok[2], &at)) return error("BAD_ARGUMENT", "start time must be an unsigned integer");
      } else if (nargs_ != 0) {
        return error("BAD_ARGUMENT", "START takes no argument or AT <box_time_us>");
      }
      if (running_) return error("BUSY", "already running; STOP first");
      if (nargs_ == 2 && (at < now + kMinStartAheadUs || at > now + kMaxStartAheadUs))
        return error("OUT_OF_RANGE", "start time not 1 ms..60 s ahead of box time");
      start_us = at;
      emitted = 0;
      late = 0;
      running_ = true;
      pf_.arm(at);
      put("START ");
      put_u64(at);
      put(" ");
      put_u64(period_ns);
      put(" ");
      put_u64(width_us);
      send();
    } else if (word_is(w, "STOP")) {
      if (!nargs(nargs_, 0)) return;
      if (!running_) return error("NOT_RUNNING", "no pulse train to stop");
      pf_.disarm();
      running_ = false;
      drain();  // the reports of the last pulses precede the STOP reply
      begin(has_seq_, seq_);
      put("STOP ");
      put_u64(emitted);
      put(" ");
      put_u64(pf_.now_us());
      send();
    } else if (word_is(w, "STATUS?")) {
      if (!nargs(nargs_, 0)) return;
      put("STATUS running=");
      put(running_ ? "1" : "0");
      put(" rate=");
      put_rate(rate_uhz_);
      put(" period_ns=");
      put_u64(period_ns);
      put(" width_us=");
      put_u64(width_us);
      put(" pulses=");
      put_u64(emitted);
      put(" start_us=");
      put_u64(start_us);
      put(" time_us=");
      put_u64(now);
      put(" overruns=");
      put_u64(lost_total);
      put(" late=");
      put_u64(late);
      send();
    } else if (word_is(w, "TIME?")) {
      if (!nargs(nargs_, 0)) return;
      put("T ");
      put_u64(pf_.now_us());  // read as late as possible: the reply goes out right after
      send();
    } else {
      error("UNKNOWN_COMMAND", "unknown command");
    }
  }

  void proto_reply() {
    put("PROTO ");
    put_u64(protocol_);
    put(" ");
    put_u64(kProtoMin);
    put(" ");
    put_u64(kProtoMax);
    send();
  }
};

}  // namespace rigcap
