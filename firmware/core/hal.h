/*
 * hal.h: the one seam between the firmware core and the hardware it runs on.
 *
 * The core calls nothing else that knows where it runs. Two implementations exist: the Arduino
 * sketch (firmware/razor_m0/, the real Razor M0 on the Arduino SAMD core) and the emulated
 * hardware the emulator runs the core against (firmware_emu/hw/). The core is a polled state
 * machine (razor_poll) that never waits for the bus: an I2C transfer is started and its result
 * looked for at a later pass (the board layer runs it from the SERCOM's interrupt), and a USB
 * packet is put in the endpoint's bank only when the bank is free. The board layer's handler of
 * the MPU-9250's INT line calls razor_data_ready (razor.h), which may preempt any of these.
 */
#ifndef RAZOR_HAL_H
#define RAZOR_HAL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
#define RAZOR_NORETURN [[noreturn]]
extern "C" {
#else
#define RAZOR_NORETURN _Noreturn
#endif

/* What hal_i2c_start and hal_i2c_poll say. */
enum hal_i2c_result {
    HAL_I2C_OK = 0,
    HAL_I2C_BUSY = 1,          /* the transfer is under way */
    HAL_I2C_NACK_ADDRESS = -1, /* nobody answered at the address: nothing was transferred */
    HAL_I2C_ERROR = -2,        /* the transfer broke off part way (NACK on data, bus error, arbitration lost) */
};

/*
 * Start one I2C transaction with the 7-bit address and return at once: write tx_len bytes (the first
 * one is normally the register address), then, when rx_len > 0, a repeated start and read rx_len
 * bytes into rx. tx and rx must stay as they are until the transfer is over. Returns HAL_I2C_BUSY
 * when it started, HAL_I2C_ERROR when the master cannot start one (one is under way, or the
 * master is not ready). After an error rx may hold partial data and a device may have consumed
 * some of the bytes (a FIFO read, for instance).
 */
int hal_i2c_start(uint8_t address, const uint8_t *tx, size_t tx_len, uint8_t *rx, size_t rx_len);

/* The last transfer: HAL_I2C_BUSY while under way, then how it ended (until the next start). */
int hal_i2c_poll(void);

/* Give the transfer under way up (it did not end in time): the master lets go of the bus. */
void hal_i2c_abort(void);

/*
 * Free a stuck bus, one whose SDA a slave holds low (reset in the middle of a byte, it waits for
 * the rest of it): the master lets go, SCL is clocked until SDA comes free (at most nine clocks),
 * then a STOP, and the master is made ready again. Returns nonzero when the bus is idle after.
 */
int hal_i2c_recover(void);

/* Microseconds since the MCU started, 32 bits: wraps every 2^32 us (71.6 minutes). */
uint32_t hal_micros(void);

/* Bytes the host has sent, up to cap; returns at once with what there is (0 if none). */
size_t hal_usb_read(uint8_t *buf, size_t cap);

/*
 * Sending goes one USB packet at a time through the CDC data IN endpoint's single bank (SAMD21
 * datasheet, the USB device's EPSTATUSn.BK1RDY): a packet put in the bank stays there until the
 * host's next IN token collects it, and only then may the next one go in. The core keeps its own
 * queue and puts a packet in only when the bank is free, so no call here ever waits for the host.
 */
#define HAL_USB_PACKET 63 /* bytes in one packet: the SparkFun SAMD core sends EPX_SIZE - 1 */

enum hal_usb_state {
    HAL_USB_NO_HOST = 0, /* not configured, or no program has the port open (DTR low) */
    HAL_USB_BUSY = 1,    /* the last packet is still in the bank */
    HAL_USB_FREE = 2,    /* the bank is free: hal_usb_send will not wait */
};

/* The IN bank's state now. */
enum hal_usb_state hal_usb_state(void);

/* Put 1..HAL_USB_PACKET bytes in the bank, for the host to collect; call only when hal_usb_state()
 * has just said HAL_USB_FREE. Returns len, or 0 when nothing went (the host went away). Never
 * waits. */
size_t hal_usb_send(const uint8_t *data, size_t len);

/* Restart the MCU (after the packet in the bank has gone out, 20 ms at most). Does not return. */
RAZOR_NORETURN void hal_reboot(void);

/* The chip's 128-bit serial number, as 16 bytes, word 0 first, each word little-endian. */
void hal_serial_number(uint8_t out[16]);

/* ---- the watchdog and the reset cause ---------------------------------------------------- */

/* Why the MCU last started: the SAMD21's PM RCAUSE register (datasheet 16.8.14), as read at boot:
 * one of these bits (a board whose layer cannot tell says HAL_RESET_POWER_ON). */
enum hal_reset_cause {
    HAL_RESET_POWER_ON = 0x01, /* POR: power applied; nothing in RAM is kept */
    HAL_RESET_BOD12 = 0x02,    /* the core supply browned out */
    HAL_RESET_BOD33 = 0x04,    /* the 3.3 V supply browned out */
    HAL_RESET_EXTERNAL = 0x10, /* the reset pin */
    HAL_RESET_WATCHDOG = 0x20, /* the watchdog was not fed in time */
    HAL_RESET_SYSTEM = 0x40,   /* a system reset request: hal_reboot */
};

uint8_t hal_reset_cause(void);

/* Start the MCU's watchdog (the SAMD21's WDT, datasheet 18): it resets the MCU unless
 * hal_watchdog_feed is called within timeout_ms, rounded up to one of its periods (8 to 16384
 * cycles of its 1.024 kHz clock, the ultra-low-power RC oscillator divided by 32, whose frequency
 * may be 22 % low to 16 % high, datasheet 37.13.5). Once started it runs until a reset. */
void hal_watchdog_start(uint32_t timeout_ms);

/* Restart the watchdog's count (WDT CLEAR = 0xA5); never waits. */
void hal_watchdog_feed(void);

/* ---- the settings row in flash ----------------------------------------------------------
 * One row of the SAMD21's flash that nothing else uses: HAL_NVM_ROW_BYTES, erased as a whole,
 * written a page (HAL_NVM_PAGE_BYTES) at a time; an erased byte reads 0xFF. */
#define HAL_NVM_ROW_BYTES 256
#define HAL_NVM_PAGE_BYTES 64

/* Results of hal_nvm_write. */
enum hal_nvm_result {
    HAL_NVM_OK = 0,
    HAL_NVM_ERROR = -1, /* the controller reported an error (or never became ready) */
};

/* The row as the flash holds it. */
void hal_nvm_read(uint8_t row[HAL_NVM_ROW_BYTES]);

/*
 * Erase the row, then write those of its pages that are not all 0xFF (an all-0xFF row: the erase
 * alone). The SAMD21G18A has no read-while-write section, so the CPU stalls on its next fetch
 * from flash until each step is done (row erase up to 6 ms, a page up to 2.5 ms), interrupt
 * handlers included: a caller does it when the MPU-9250's FIFO has just been read. Meanwhile the
 * chips go on sampling and hal_micros() goes on counting; an INT edge during the stall is not
 * stamped (the board layer drops it: its time is unknown), so the driver times that sample by
 * the period. Returns HAL_NVM_OK or HAL_NVM_ERROR; the caller reads the row back to be sure.
 */
int hal_nvm_write(const uint8_t row[HAL_NVM_ROW_BYTES]);

#ifdef __cplusplus
}
#endif

#endif /* RAZOR_HAL_H */
