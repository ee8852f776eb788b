#include "mag.h"

#include <stddef.h>

#include "hal.h"
#include "mpu9250_regs.h"
#include "razor_tables.h"

static void mag_enter(struct mag *mag, enum mag_state state, uint64_t now)
{
    mag->state = state;
    mag->since = now;
    mag->step = 0;
}

/* Start reading len bytes from reg into mag->rx, for op; false when the bus is taken. */
static bool mag_read(struct mag *mag, struct bus *bus, uint64_t now, enum mag_op op, uint8_t reg, size_t len)
{
    return i2c_dev_read(&mag->i2c, bus, now, op, reg, mag->rx, len);
}

static uint8_t mag_cntl1(const struct mag_settings *s)
{
    return (uint8_t)((s->bit16 ? AK8963_CNTL1_BIT16 : 0u) | (s->mode & AK8963_MODE_MASK));
}

static int16_t le16(const uint8_t *b)
{
    int32_t v = ((int32_t)b[1] << 8) | b[0];
    return (int16_t)(v >= 32768 ? v - 65536 : v);
}

void mag_init(struct mag *mag, const struct mag_settings *want, uint64_t now)
{
    *mag = (struct mag){.i2c = I2C_DEV_INIT(BUS_MAG, AK8963_ADDRESS)};
    mag->want = *want;
    mag_enter(mag, MAG_PROBE, now);
}

void mag_configure(struct mag *mag, const struct mag_settings *want)
{
    mag->want = *want; /* a running driver changes mode through power-down at its next pass */
}

void mag_restart(struct mag *mag, uint64_t now)
{
    mag->n.resets++;
    if (mag->i2c.op != MAG_OP_NONE) {
        mag->i2c.op = MAG_OP_STALE; /* its result is taken (the bus is shared) and thrown away */
    }
    mag->tries = 0;
    mag_enter(mag, MAG_PROBE, now);
}

/* A measurement was read (ST1 said ready): the reading, unless it overflowed. */
static bool mag_reading(struct mag *mag)
{
    const uint8_t *b = mag->rx; /* HXL .. HZH, ST2 */
    /* the next look an eighth of a period early, from the look that found this one (not from when
     * its transfers ended, which the bus's other user may delay): the AK8963's clock is its own, so
     * a look timed from this read would drift against its measurements until one overwrote another */
    mag->expected = mag->last_look + mag->period_us - mag->period_us / 8u;
    if (mag->st1 & AK8963_ST1_DOR) {
        mag->n.overruns++;
    }
    if (b[6] & AK8963_ST2_HOFL) {
        mag->n.overflows++;
        return false;
    }
    for (int i = 0; i < 3; i++) {
        mag->counts[i] = le16(&b[2 * i]);
    }
    mag->n.samples++;
    return true;
}

/* ST1 is read when a measurement is expected (an eighth of a period early), and while it is not
 * there, every eighth of a period after. */
static uint64_t mag_look_from(const struct mag *mag)
{
    return mag->last_look < mag->expected ? mag->expected : mag->last_look + mag->period_us / 8u;
}

/* The fuse ROM's adjustments, once, in double: each reading then costs a float multiply. */
static void mag_scales(struct mag *mag)
{
    for (int i = 0; i < 3; i++) {
        mag->asa[i] = mag->rx[i];
        const double adjust = mag_adjustment(mag->asa[i]) * RAZOR_GAUSS_PER_UT;
        mag->scale[0][i] = (float)(RAZOR_MAG_UT_14 * adjust);
        mag->scale[1][i] = (float)(RAZOR_MAG_UT_16 * adjust);
    }
}

/* The transfer under way ended; true when it brought a new reading. */
static bool mag_done(struct mag *mag, uint64_t now, int result)
{
    const enum mag_op op = (enum mag_op)mag->i2c.op;
    const bool ok = i2c_dev_done(&mag->i2c, result);
    switch (op) {
    case MAG_OP_WIA:
        if (!ok) {
            if (++mag->tries >= 3) { /* one bus error is not an absence */
                mag->absence = IMU_NO_ANSWER;
                mag_enter(mag, MAG_ABSENT, now);
            }
            return false;
        }
        mag->wia = mag->rx[0];
        if (mag->wia != AK8963_WIA_VALUE) {
            mag->absence = IMU_WRONG_ID;
            mag_enter(mag, MAG_ABSENT, now);
            return false;
        }
        mag->absence = IMU_FOUND;
        mag->step = 1; /* then the soft reset */
        return false;
    case MAG_OP_SRST:
        if (ok) {
            mag_enter(mag, MAG_RESET_WAIT, now);
        }
        return false;
    case MAG_OP_FUSE:
        if (ok) {
            mag_enter(mag, MAG_FUSE_WAIT, now);
        }
        return false;
    case MAG_OP_ASA:
        if (ok) {
            mag_scales(mag);
            mag->step = 1; /* the adjustments are in: power down next */
        }
        return false;
    case MAG_OP_FUSE_OFF:
    case MAG_OP_POWER_DOWN:
        if (ok) {
            mag_enter(mag, MAG_POWER_DOWN_WAIT, now);
        }
        return false;
    case MAG_OP_MODE:
        if (ok) {
            mag->step = 1; /* written: read it back next */
        }
        return false;
    case MAG_OP_MODE_BACK:
        if (!ok) {
            mag->step = 0;
            return false;
        }
        if (mag->rx[0] != mag_cntl1(&mag->want)) {
            mag->n.register_mismatches++;
            mag_restart(mag, now);
            return false;
        }
        mag->applied = mag->want;
        mag->period_us = mag->applied.mode == AK8963_MODE_CONTINUOUS_8HZ ? 125000u : 10000u;
        mag->expected = now + mag->period_us;
        mag->check_at = now + RAZOR_REGISTER_CHECK_US;
        mag_enter(mag, MAG_RUN, now);
        return false;
    case MAG_OP_CHECK:
        if (ok && mag->rx[0] != mag_cntl1(&mag->applied)) {
            mag->n.register_mismatches++;
            mag_restart(mag, now);
        }
        return false;
    case MAG_OP_ST1:
        mag->st1 = ok ? mag->rx[0] : 0u;
        return false; /* when ready, the data next */
    case MAG_OP_DATA:
        mag->st1 = 0;
        return ok && mag_reading(mag);
    case MAG_OP_STALE:
    case MAG_OP_NONE:
        return false;
    }
    return false;
}

/* Running: a new mode goes through power-down; CNTL1 read back when due; ST1 when a measurement
 * is expected, the data when ST1 says it is ready. */
static void mag_run(struct mag *mag, struct bus *bus, uint64_t now)
{
    if (mag_cntl1(&mag->want) != mag_cntl1(&mag->applied)) {
        (void)i2c_dev_write(&mag->i2c, bus, now, MAG_OP_POWER_DOWN, AK8963_CNTL1, AK8963_MODE_POWER_DOWN);
        return;
    }
    if (mag->st1 & AK8963_ST1_DRDY) {
        (void)mag_read(mag, bus, now, MAG_OP_DATA, AK8963_HXL, sizeof mag->rx);
        return;
    }
    if (now >= mag->check_at) {
        if (mag_read(mag, bus, now, MAG_OP_CHECK, AK8963_CNTL1, 1)) {
            mag->check_at = now + RAZOR_REGISTER_CHECK_US;
        }
        return;
    }
    if (now >= mag_look_from(mag) && mag_read(mag, bus, now, MAG_OP_ST1, AK8963_ST1, 1)) {
        mag->last_look = now;
    }
}

bool mag_poll(struct mag *mag, struct bus *bus, uint64_t now, bool start)
{
    bool fresh = false;
    if (mag->i2c.op != MAG_OP_NONE) {
        const int result = bus_result(bus, BUS_MAG, now);
        if (result == BUS_PENDING) {
            return false;
        }
        fresh = mag_done(mag, now, result);
    }
    if (!start) {
        return fresh;
    }
    if (mag->i2c.failures > RAZOR_FAILURES_MAX && mag->state != MAG_ABSENT) {
        mag->i2c.failures = 0;
        mag_restart(mag, now);
    }
    switch (mag->state) {
    case MAG_PROBE:
        if (mag->step == 1) {
            (void)i2c_dev_write(&mag->i2c, bus, now, MAG_OP_SRST, AK8963_CNTL2, AK8963_CNTL2_SRST);
        } else {
            (void)mag_read(mag, bus, now, MAG_OP_WIA, AK8963_WIA, 1);
        }
        return fresh;
    case MAG_RESET_WAIT:
        if (now - mag->since >= AK8963_RESET_WAIT_US) {
            (void)i2c_dev_write(&mag->i2c, bus, now, MAG_OP_FUSE, AK8963_CNTL1, AK8963_MODE_FUSE_ROM);
        }
        return fresh;
    case MAG_FUSE_WAIT:
        if (now - mag->since >= AK8963_MODE_WAIT_US) {
            if (mag->step == 1) {
                (void)i2c_dev_write(&mag->i2c, bus, now, MAG_OP_FUSE_OFF, AK8963_CNTL1, AK8963_MODE_POWER_DOWN);
            } else {
                (void)mag_read(mag, bus, now, MAG_OP_ASA, AK8963_ASAX, 3);
            }
        }
        return fresh;
    case MAG_POWER_DOWN_WAIT:
        if (now - mag->since >= AK8963_MODE_WAIT_US) {
            if (mag->step == 1) {
                (void)mag_read(mag, bus, now, MAG_OP_MODE_BACK, AK8963_CNTL1, 1);
            } else {
                (void)i2c_dev_write(&mag->i2c, bus, now, MAG_OP_MODE, AK8963_CNTL1, mag_cntl1(&mag->want));
            }
        }
        return fresh;
    case MAG_RUN:
        mag_run(mag, bus, now);
        return fresh;
    case MAG_ABSENT:
        if (now - mag->since >= RAZOR_PROBE_RETRY_US) {
            mag->tries = 0;
            mag_enter(mag, MAG_PROBE, now);
        }
        return fresh;
    }
    return fresh;
}

uint64_t mag_next_due(const struct mag *mag)
{
    if (mag->i2c.op != MAG_OP_NONE) {
        return UINT64_MAX; /* the transfer's end (or its deadline, bus_next_due) */
    }
    switch (mag->state) {
    case MAG_RESET_WAIT:
        return mag->since + AK8963_RESET_WAIT_US;
    case MAG_FUSE_WAIT:
    case MAG_POWER_DOWN_WAIT:
        return mag->since + AK8963_MODE_WAIT_US;
    case MAG_ABSENT:
        return mag->since + RAZOR_PROBE_RETRY_US;
    case MAG_RUN: {
        uint64_t data = mag_look_from(mag);
        if (mag_cntl1(&mag->want) != mag_cntl1(&mag->applied) || (mag->st1 & AK8963_ST1_DRDY)) {
            data = 0; /* a new mode to set, or a measurement to read */
        }
        return data < mag->check_at ? data : mag->check_at;
    }
    default:
        return 0;
    }
}
