// hal.h on the Arduino SAMD core (SparkFun's board package for the Razor M0), but for its I2C calls:
// those are the board layer's own SERCOM3 master (i2c_sercom.c), and Arduino's Wire is not used.
//
// Facts of that core this relies on: SerialUSB.write(data, len) with len < 64 (EPX_SIZE) is one
// call of USBDeviceClass::send, which puts the bytes in the CDC data IN endpoint's bank and returns
// at once when the bank is free (EPSTATUS.BK1RDY clear: the host has collected the packet before);
// only with the bank still full does it wait (up to 70 ms), which hal_usb_state keeps it from ever
// doing. SerialUSB.availableForWrite always says 63, so the bank's state is read from the USB
// device's registers: the IN endpoint is 3 (USBDesc.h, CDC_ENDPOINT_IN), EPSTATUSn at 0x41005106 +
// 0x20 n, BK1RDY its bit 7 (SAM D21 datasheet, the USB device registers). The SAMD21's 128-bit
// serial number is four words at 0x0080A00C, 0x0080A040, 0x0080A044 and 0x0080A048 (datasheet
// 9.3.3), the order the core's USB serial-number string uses.

#include <Arduino.h>

#include "board.h"
#include "hal.h"
#include "samd21.h"

#define USB_EPSTATUS(n) REG8(0x41005106u + 0x20u * (n))
#define USB_EPSTATUS_BK1RDY 0x80u
static const uint32_t CDC_IN_ENDPOINT = 3;

uint32_t hal_micros(void)
{
    return micros() + board_nvm_lost_us();  // the SysTick interrupts a flash write stalled (nvm.c)
}

size_t hal_usb_read(uint8_t *buf, size_t cap)
{
    size_t n = 0;
    while (n < cap && SerialUSB.available() > 0) {
        const int c = SerialUSB.read();
        if (c < 0) {
            break;
        }
        buf[n++] = (uint8_t)c;
    }
    return n;
}

enum hal_usb_state hal_usb_state(void)
{
    if (!USBDevice.configured() || !SerialUSB.dtr()) {
        return HAL_USB_NO_HOST;
    }
    return (USB_EPSTATUS(CDC_IN_ENDPOINT) & USB_EPSTATUS_BK1RDY) ? HAL_USB_BUSY : HAL_USB_FREE;
}

size_t hal_usb_send(const uint8_t *data, size_t len)
{
    const size_t sent = SerialUSB.write(data, len);
    return sent == len ? len : 0;
}

void hal_reboot(void)
{
    SerialUSB.flush();
    delay(20);  // the acknowledgement goes out
    NVIC_SystemReset();
    for (;;) {
    }
}

void hal_serial_number(uint8_t out[16])
{
    static const uint32_t words[4] = {0x0080A00C, 0x0080A040, 0x0080A044, 0x0080A048};
    for (int k = 0; k < 4; k++) {
        const uint32_t w = *(const volatile uint32_t *)words[k];
        for (int i = 0; i < 4; i++) {
            out[4 * k + i] = (uint8_t)(w >> (8 * i));
        }
    }
}
