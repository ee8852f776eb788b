/* The stand-in's Arduino.h: the calls the sketch makes, with the Arduino SAMD core's signatures. */
#ifndef ARDUINO_STANDIN_H
#define ARDUINO_STANDIN_H
#include <stddef.h>
#include <stdint.h>
#ifdef __cplusplus
extern "C" {
#endif
unsigned long micros(void);
void delay(unsigned long ms);
void NVIC_SystemReset(void);
#ifdef __cplusplus
}

class Serial_ {
public:
    void begin(uint32_t baud);
    int available(void);
    int read(void);
    size_t write(const uint8_t *buffer, size_t size);
    void flush(void);
    bool dtr(void);
};
extern Serial_ SerialUSB;

class USBDeviceClass {
public:
    bool configured(void);
};
extern USBDeviceClass USBDevice;
#endif
#endif
