/* The stand-in's Wire: the Arduino SAMD core's TwoWire calls the sketch makes. */
#ifndef WIRE_STANDIN_H
#define WIRE_STANDIN_H
#include "Arduino.h"
class TwoWire {
public:
    void begin(void);
    void setClock(uint32_t frequency);
    void beginTransmission(uint8_t address);
    size_t write(const uint8_t *data, size_t quantity);
    uint8_t endTransmission(bool stopBit);
    uint8_t requestFrom(uint8_t address, size_t quantity, bool stopBit);
    int read(void);
};
extern TwoWire Wire;
#endif
