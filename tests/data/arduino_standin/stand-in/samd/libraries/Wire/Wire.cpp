#include "Wire.h"

TwoWire Wire;

void TwoWire::begin(void) {}
void TwoWire::setClock(uint32_t) {}
void TwoWire::beginTransmission(uint8_t) {}
size_t TwoWire::write(const uint8_t *, size_t quantity) { return quantity; }
uint8_t TwoWire::endTransmission(bool) { return 2; }
uint8_t TwoWire::requestFrom(uint8_t, size_t, bool) { return 0; }
int TwoWire::read(void) { return -1; }
