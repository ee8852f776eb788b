/*
 * i2c_dev: one chip on the shared bus (bus.h) as its driver reaches it, for the imu and the mag
 * drivers alike. A register read or write starts a transfer for the driver's op (its own enum, 0
 * for none); i2c_dev_done takes its result at a later pass. Failures in a row past
 * RAZOR_FAILURES_MAX send the driver back through reset (STYLE 15).
 */
#ifndef RAZOR_I2C_DEV_H
#define RAZOR_I2C_DEV_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "bus.h"

#define I2C_DEV_IDLE 0u /* no transfer under way (IMU_OP_NONE, MAG_OP_NONE) */

struct i2c_dev {
    uint32_t transfers;  /* started */
    uint32_t errors;     /* failed */
    enum bus_user user;  /* whose transfers these are on the bus */
    uint8_t address;     /* the chip's 7-bit I2C address */
    uint8_t op;          /* what the transfer under way is for (the driver's enum), I2C_DEV_IDLE: none */
    uint8_t failures;    /* failed transfers in a row */
};

/* A device idle, nothing counted, as a struct's initialiser. */
#define I2C_DEV_INIT(bus_user, i2c_address) {.user = (bus_user), .address = (i2c_address), .op = I2C_DEV_IDLE}

/* Start reading len bytes from reg into rx (the driver's buffer, left as it is until the result is
 * taken), for op; false when the bus is taken (try again at a later pass). */
bool i2c_dev_read(struct i2c_dev *dev, struct bus *bus, uint64_t now, uint8_t op, uint8_t reg, uint8_t *rx,
                  size_t len);

/* Start writing value to reg, for op; false when the bus is taken. */
bool i2c_dev_write(struct i2c_dev *dev, struct bus *bus, uint64_t now, uint8_t op, uint8_t reg, uint8_t value);

/* The transfer under way ended with result (bus_result, not BUS_PENDING): counted, and the device
 * idle again; true when it went through. */
bool i2c_dev_done(struct i2c_dev *dev, int result);

#endif /* RAZOR_I2C_DEV_H */
