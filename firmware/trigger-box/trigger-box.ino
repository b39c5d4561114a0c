// rigcap trigger box: reference firmware for the Raspberry Pi Pico (RP2040), arduino-pico core.
//
// Emits FSYNC pulses on GPIO 2 from a hardware timer alarm and reports each one over USB CDC serial with its
// microsecond box time (the RP2040's 64-bit 1 MHz timer: it never wraps and nothing adjusts it). The protocol
// lives in box_core.h, shared with the host build the conformance tests run; this file is only the board:
// timer interrupt, GPIO and serial. See README.md (wiring, flashing) and docs/trigger-box.md (protocol).
//
// Edge timing: the alarm fires kSpinUs early and the interrupt spins on the timer register to the exact
// microsecond, then sets the pin, so the rising edge lands within about 1 us of its scheduled box time however
// long the interrupt took to enter (USB interrupts, flash cache misses). An edge later than kLateUs anyway is
// counted in STATUS late=. The report always carries the scheduled time.

#include <Arduino.h>

#include "box_core.h"
#include "hardware/gpio.h"
#include "hardware/irq.h"
#include "hardware/sync.h"
#include "hardware/timer.h"
#include "pico/unique_id.h"

static const uint kPulsePin = 2;     // FSYNC out: through the level shifter (README.md), never straight to a camera
static const uint64_t kSpinUs = 40;  // the alarm fires this much before the edge
static const uint64_t kLateUs = 2;

class PicoPlatform : public rigcap::Platform {
 public:
  uint64_t now_us() override { return time_us_64(); }
  void arm(uint64_t start_us) override;
  void disarm() override;
  bool host_connected() override { return static_cast<bool>(Serial); }
  bool can_write(size_t n) override { return Serial.availableForWrite() >= static_cast<int>(n); }
  void write(const char* s, size_t n) override {
    Serial.write(reinterpret_cast<const uint8_t*>(s), n);
    Serial.flush();  // hand the line to USB now: TIME? replies and pulse reports must not wait in a buffer
  }
  const char* serial_number() override {
    if (serial_[0] == 0) pico_get_unique_board_id_string(serial_, sizeof(serial_));
    return serial_;
  }

 private:
  char serial_[2 * PICO_UNIQUE_BOARD_ID_SIZE_BYTES + 1] = {0};
};

static PicoPlatform g_platform;
static rigcap::BoxCore g_box(g_platform);
static int g_alarm = -1;
static volatile bool g_armed = false;
static volatile bool g_high = false;
static volatile uint32_t g_index = 0;         // index of the next rising edge
static volatile uint64_t g_next_rise_us = 0;  // its box time

// One edge of the pulse train; returns the box time at which the alarm must fire next.
static uint64_t __not_in_flash_func(pulse_step)() {
  if (!g_high) {
    const uint64_t t = g_next_rise_us;
    const uint32_t t_low = static_cast<uint32_t>(t);
    while (static_cast<int32_t>(timer_hw->timerawl - t_low) < 0) {
      // spin to the exact microsecond
    }
    gpio_put(kPulsePin, 1);
    const uint32_t late = timer_hw->timerawl - t_low;
    g_high = true;
    const uint32_t index = g_index;
    g_index = index + 1;
    g_next_rise_us = rigcap::pulse_time_us(g_box.start_us, g_box.period_ns, index + 1);
    if (late > kLateUs) g_box.late = g_box.late + 1;
    g_box.on_pulse(index, t);
    return t + g_box.width_us;
  }
  gpio_put(kPulsePin, 0);
  g_high = false;
  return g_next_rise_us - kSpinUs;
}

static void __not_in_flash_func(on_alarm)(uint alarm_num) {
  if (!g_armed) return;
  uint64_t target = pulse_step();
  // hardware_alarm_set_target returns true when the target has already passed: take that step now.
  while (hardware_alarm_set_target(alarm_num, from_us_since_boot(target))) {
    if (!g_armed) return;
    target = pulse_step();
  }
}

void PicoPlatform::arm(uint64_t start_us) {
  g_index = 0;
  g_high = false;
  g_next_rise_us = start_us;
  g_armed = true;
  const uint32_t irq_state = save_and_disable_interrupts();
  if (hardware_alarm_set_target(g_alarm, from_us_since_boot(start_us - kSpinUs))) {
    on_alarm(g_alarm);  // START AT less than kSpinUs ahead cannot happen (the core demands 1 ms), but be safe
  }
  restore_interrupts(irq_state);
}

void PicoPlatform::disarm() {
  g_armed = false;  // an alarm interrupt from here on returns at once
  hardware_alarm_cancel(g_alarm);
  gpio_put(kPulsePin, 0);  // a pulse in progress ends now
  g_high = false;
}

void setup() {
  gpio_init(kPulsePin);
  gpio_set_dir(kPulsePin, GPIO_OUT);
  gpio_put(kPulsePin, 0);
  gpio_set_drive_strength(kPulsePin, GPIO_DRIVE_STRENGTH_12MA);
  gpio_set_slew_rate(kPulsePin, GPIO_SLEW_RATE_FAST);
  pinMode(LED_BUILTIN, OUTPUT);
  digitalWrite(LED_BUILTIN, LOW);

  g_alarm = hardware_alarm_claim_unused(true);
  hardware_alarm_set_callback(g_alarm, on_alarm);
  // The pulse interrupt outranks USB so that it enters well within kSpinUs.
#if PICO_SDK_VERSION_MAJOR >= 2
  irq_set_priority(hardware_alarm_get_irq_num(g_alarm), PICO_HIGHEST_IRQ_PRIORITY);
#else
  irq_set_priority(TIMER_IRQ_0 + g_alarm, PICO_HIGHEST_IRQ_PRIORITY);
#endif

  Serial.begin(115200);  // USB CDC: the baud rate is ignored, any host setting works
}

void loop() {
  while (Serial.available() > 0) g_box.feed(static_cast<char>(Serial.read()));
  g_box.drain();
  static bool led = false;
  if (g_box.running() != led) {  // LED on while the pulse train runs (not from the interrupt: on a Pico W the
    led = g_box.running();       // LED sits behind the wireless chip)
    digitalWrite(LED_BUILTIN, led ? HIGH : LOW);
  }
}
