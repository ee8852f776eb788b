/* The stand-in's core: setup() once, loop() for ever; every call does nothing. */
#include "Arduino.h"

void setup(void);
void loop(void);

Serial_ SerialUSB;
USBDeviceClass USBDevice;

void Serial_::begin(uint32_t) {}
int Serial_::available(void) { return 0; }
int Serial_::read(void) { return -1; }
size_t Serial_::write(const uint8_t *, size_t size) { return size; }
void Serial_::flush(void) {}
bool Serial_::dtr(void) { return true; }
bool USBDeviceClass::configured(void) { return true; }

extern "C" {
unsigned long micros(void) { return 0; }
void delay(unsigned long) {}
void NVIC_SystemReset(void) { for (;;) {} }
}

int main(void)
{
    setup();
    for (;;) {
        loop();
    }
}
