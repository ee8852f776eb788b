#include "i2c_dev.h"

static bool i2c_dev_start(struct i2c_dev *dev, struct bus *bus, uint64_t now, uint8_t op, const uint8_t *tx,
                          size_t tx_len, uint8_t *rx, size_t rx_len)
{
    if (!bus_start(bus, dev->user, now, dev->address, tx, tx_len, rx, rx_len)) {
        return false;
    }
    dev->transfers++;
    dev->op = op;
    return true;
}

bool i2c_dev_read(struct i2c_dev *dev, struct bus *bus, uint64_t now, uint8_t op, uint8_t reg, uint8_t *rx,
                  size_t len)
{
    return i2c_dev_start(dev, bus, now, op, &reg, 1, rx, len);
}

bool i2c_dev_write(struct i2c_dev *dev, struct bus *bus, uint64_t now, uint8_t op, uint8_t reg, uint8_t value)
{
    const uint8_t tx[BUS_TX_MAX] = {reg, value};
    return i2c_dev_start(dev, bus, now, op, tx, 2, NULL, 0);
}

bool i2c_dev_done(struct i2c_dev *dev, int result)
{
    dev->op = I2C_DEV_IDLE;
    if (result == BUS_OK) {
        dev->failures = 0;
        return true;
    }
    dev->errors++;
    if (dev->failures < UINT8_MAX) {
        dev->failures++;
    }
    return false;
}
