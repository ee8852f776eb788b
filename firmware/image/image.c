/*
 * The minimal board of the ARM image: the core linked for the SAMD21's Cortex-M0+ behind the
 * bootloader, with hal.h as stubs at their own symbols. The image is what CI builds to check the
 * ARM build and its size, and what firmware_emu/arm.py runs under the unicorn CPU emulator: it
 * serves every call through hal.h from the emulated board's hardware (the stubs below never run),
 * and calls the entry points below. The real board is firmware/razor_m0, the Arduino sketch.
 */
#include "hal.h"
#include "razor.h"

#define IMAGE_COUNTERS_MAX 64 /* at least razor_counters' count (44 today): tests/test_arm.py compares them all */

struct razor image_razor;
float image_params[RAZOR_PARAM_COUNT];
uint32_t image_options; /* IMAGE_PARAMS: boot with image_params; IMAGE_STREAM: stream from boot */
uint32_t image_counters[IMAGE_COUNTERS_MAX];
/* RAM the start-up code does not clear (the linker script's .noinit): what a reset leaves */
__attribute__((section(".noinit"))) struct razor_retained image_retained;

#define IMAGE_PARAMS 1u
#define IMAGE_STREAM 2u

/* ---- hal.h: served by the runner at each function's first instruction (noipa: no caller may assume
 * what a stub returns) ---- */

__attribute__((noipa)) int hal_i2c_start(uint8_t address, const uint8_t *tx, size_t tx_len, uint8_t *rx,
                                            size_t rx_len)
{
    (void)address, (void)tx, (void)tx_len, (void)rx, (void)rx_len;
    return HAL_I2C_ERROR;
}

__attribute__((noipa)) int hal_i2c_poll(void)
{
    return HAL_I2C_ERROR;
}

__attribute__((noipa)) void hal_i2c_abort(void)
{
}

__attribute__((noipa)) int hal_i2c_recover(void)
{
    return 0;
}

__attribute__((noipa)) uint32_t hal_micros(void)
{
    return 0;
}

__attribute__((noipa)) size_t hal_usb_read(uint8_t *buf, size_t cap)
{
    (void)buf, (void)cap;
    return 0;
}

__attribute__((noipa)) enum hal_usb_state hal_usb_state(void)
{
    return HAL_USB_NO_HOST;
}

__attribute__((noipa)) size_t hal_usb_send(const uint8_t *data, size_t len)
{
    (void)data, (void)len;
    return 0;
}

__attribute__((noipa)) RAZOR_NORETURN void hal_reboot(void)
{
    for (;;) {
    }
}

__attribute__((noipa)) void hal_serial_number(uint8_t out[16])
{
    for (int i = 0; i < 16; i++) {
        out[i] = 0;
    }
}

__attribute__((noipa)) uint8_t hal_reset_cause(void)
{
    return HAL_RESET_POWER_ON;
}

__attribute__((noipa)) void hal_watchdog_start(uint32_t timeout_ms)
{
    (void)timeout_ms;
}

__attribute__((noipa)) void hal_watchdog_feed(void)
{
}

__attribute__((noipa)) void hal_nvm_read(uint8_t row[HAL_NVM_ROW_BYTES])
{
    for (int i = 0; i < HAL_NVM_ROW_BYTES; i++) {
        row[i] = 0xFF;
    }
}

__attribute__((noipa)) int hal_nvm_write(const uint8_t row[HAL_NVM_ROW_BYTES])
{
    (void)row;
    return HAL_NVM_ERROR;
}

/* Not hal.h: the runner's own question, served as the calls above are: whether an edge of the INT
 * line that came during the last call is still to be handled (then micros() reads its time). */
__attribute__((noipa)) uint32_t image_irq_pending(void)
{
    return 0;
}

/* ---- the data-ready interrupt: the NMI (the MPU-9250's INT is on PA08, the EIC's NMI line) ---- */

void image_nmi(void)
{
    razor_data_ready(&image_razor);
}

/* unicorn has no NVIC: an edge during a hal.h call (which takes bus or USB time) is handled when
 * the call returns, as if it had preempted it, by the runner sending the call's return here, with
 * its result, instead of to its caller. */
int image_preempted(int result)
{
    while (image_irq_pending()) {
        image_nmi();
    }
    return result;
}

/* ---- entry points ---- */

void image_power_on(void)
{
    const struct razor_boot boot = {(image_options & IMAGE_PARAMS) ? image_params : NULL,
                                    (image_options & IMAGE_STREAM) != 0, &image_retained};
    razor_init(&image_razor, &boot);
}

void image_pass(void)
{
    razor_poll(&image_razor);
}

uint64_t image_next_due(void)
{
    return razor_next_due(&image_razor);
}

uint64_t image_clock(void)
{
    return image_razor.clock.time;
}

uint32_t image_pending(void)
{
    return razor_pending(&image_razor);
}

uint32_t image_usb_queued(void)
{
    return razor_usb_queued(&image_razor);
}

int32_t image_streaming(void)
{
    return razor_streaming(&image_razor);
}

uint32_t image_read_counters(void)
{
    return (uint32_t)razor_counters(&image_razor, image_counters, IMAGE_COUNTERS_MAX);
}

int main(void)
{
    image_power_on();
    for (;;) {
        razor_poll(&image_razor);
    }
}
