#include "emu_hw.h"

#include <math.h>
#include <string.h>

#include "hal.h"
#include "mag.h"
#include "mpu9250_regs.h"
#include "razor_tables.h"

#define MPU_WRONG_ID 0x70 /* an MPU-6500: the same part without the magnetometer */
#define AK_WRONG_ID 0x00

static void usb_device_reset(struct emu_hw *hw); /* the USB section, below */

/* ---- random numbers (splitmix64) ---------------------------------------------------------- */

static uint64_t rng_next(struct emu_hw *hw)
{
    uint64_t z = (hw->rng += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static double rng_uniform(struct emu_hw *hw)
{
    return (double)(rng_next(hw) >> 11) * (1.0 / 9007199254740992.0);
}

/* ---- MPU-9250 ----------------------------------------------------------------------------- */

/* An ADC reading: rounded half to even (as numpy.rint), saturated at [lo, hi]. */
static int16_t adc(double counts, int32_t lo, int32_t hi)
{
    const double r = nearbyint(counts);
    if (r > (double)hi) {
        return (int16_t)hi;
    }
    if (r < (double)lo) {
        return (int16_t)lo;
    }
    return (int16_t)r;
}

static void mpu_reset(struct emu_hw *hw)
{
    memset(hw->mpu, 0, sizeof hw->mpu);
    hw->mpu[MPU9250_PWR_MGMT_1] = 0x01;
    hw->mpu[MPU9250_WHO_AM_I] = hw->opt.imu_fault == EMU_CHIP_WRONG_ID ? MPU_WRONG_ID : MPU9250_WHO_AM_I_VALUE;
    hw->fifo_head = 0;
    hw->fifo_count = 0;
}

static void ak_reset(struct emu_hw *hw)
{
    memset(hw->ak, 0, sizeof hw->ak);
    hw->ak[AK8963_WIA] = hw->opt.mag_fault == EMU_CHIP_WRONG_ID ? AK_WRONG_ID : AK8963_WIA_VALUE;
    hw->ak[0x01] = 0x9A; /* INFO */
}

static int ak_mode_measuring(uint8_t mode)
{
    return mode == AK8963_MODE_CONTINUOUS_8HZ || mode == AK8963_MODE_CONTINUOUS_100HZ;
}

static int64_t grid_time(int64_t t0, double period, int64_t k)
{
    return t0 + (int64_t)llround((double)k * period);
}

/* The first grid index whose time is after t. */
static int64_t grid_after(int64_t t0, double period, int64_t t)
{
    int64_t k = t <= t0 ? 1 : (int64_t)floor((double)(t - t0) / period) + 1;
    while (k > 1 && grid_time(t0, period, k - 1) > t) {
        k--;
    }
    while (grid_time(t0, period, k) <= t) {
        k++;
    }
    return k;
}

/* The configuration the registers make; a change starts a new epoch (queued samples are void). */
static void chip_update(struct emu_hw *hw)
{
    struct emu_chip_config c = hw->config;
    const uint8_t dlpf = hw->mpu[MPU9250_CONFIG] & MPU9250_CONFIG_DLPF_MASK;
    const uint8_t fchoice_b = hw->mpu[MPU9250_GYRO_CONFIG] & MPU9250_GYRO_FCHOICE_B_MASK;
    double rate;
    if (fchoice_b) {
        c.gyro_dlpf_hz = (fchoice_b & 1u) ? 8800.0 : 3600.0;
        rate = 32000.0;
    } else {
        c.gyro_dlpf_hz = RAZOR_GYRO_DLPF_HZ[dlpf];
        rate = RAZOR_GYRO_RATE_HZ[dlpf];
        if (dlpf >= 1 && dlpf <= 6) {
            rate /= 1.0 + hw->mpu[MPU9250_SMPLRT_DIV];
        }
    }
    const uint32_t nominal = (uint32_t)lround(1e6 / rate);
    const uint8_t accel2 = hw->mpu[MPU9250_ACCEL_CONFIG2];
    c.accel_dlpf_hz = (accel2 & MPU9250_ACCEL_FCHOICE_B) ? 1130.0 : RAZOR_ACCEL_DLPF_HZ[accel2 & MPU9250_A_DLPF_MASK];
    c.gyro_scale = RAZOR_GYRO_SCALE[(hw->mpu[MPU9250_GYRO_CONFIG] & MPU9250_GYRO_FS_MASK) >> MPU9250_GYRO_FS_SHIFT];
    c.accel_scale = RAZOR_ACCEL_SCALE[(hw->mpu[MPU9250_ACCEL_CONFIG] & MPU9250_ACCEL_FS_MASK) >> MPU9250_ACCEL_FS_SHIFT];
    c.imu_sampling = !(hw->mpu[MPU9250_PWR_MGMT_1] & MPU9250_SLEEP);
    c.fifo_enabled = (hw->mpu[MPU9250_FIFO_EN] & 0xF8u) != 0;
    if (nominal != c.imu_nominal_us) {
        c.imu_nominal_us = nominal;
        c.imu_period_ns = 1e9 / rate / (1.0 + hw->opt.imu_ppm * 1e-6); /* the chip's own clock */
        c.imu_t0_ns = hw->now; /* the divider starts again */
    }
    const uint8_t mode = hw->ak[AK8963_CNTL1] & AK8963_MODE_MASK;
    const int32_t measuring = ak_mode_measuring(mode);
    const uint32_t mag_nominal = mode == AK8963_MODE_CONTINUOUS_8HZ ? 125000u : 10000u;
    if (measuring && (!c.mag_measuring || mag_nominal != c.mag_nominal_us)) {
        c.mag_t0_ns = hw->now;
    }
    c.mag_measuring = measuring;
    c.mag_nominal_us = measuring ? mag_nominal : 0u;
    c.mag_period_ns = measuring ? mag_nominal * 1e3 / (1.0 + hw->opt.mag_ppm * 1e-6) : 0.0;
    c.mag_bits = (hw->ak[AK8963_CNTL1] & AK8963_CNTL1_BIT16) ? 16 : 14;
    const struct emu_chip_config *o = &hw->config;
    const int imu_changed = c.imu_period_ns != o->imu_period_ns || c.imu_t0_ns != o->imu_t0_ns ||
                            c.gyro_scale != o->gyro_scale || c.accel_scale != o->accel_scale ||
                            c.gyro_dlpf_hz != o->gyro_dlpf_hz || c.accel_dlpf_hz != o->accel_dlpf_hz ||
                            c.imu_sampling != o->imu_sampling || c.fifo_enabled != o->fifo_enabled;
    const int mag_changed = c.mag_measuring != o->mag_measuring || c.mag_period_ns != o->mag_period_ns ||
                            c.mag_t0_ns != o->mag_t0_ns || c.mag_bits != o->mag_bits;
    if (!imu_changed && !mag_changed) {
        return;
    }
    /* samples given for the old timing or filters are void: the source makes them again (those
     * a pass would have taken after the change are not taken); the full scales, the FIFO and
     * sleep act as each sample is taken, and void nothing */
    const int imu_void = c.imu_period_ns != o->imu_period_ns || c.imu_t0_ns != o->imu_t0_ns ||
                         c.gyro_dlpf_hz != o->gyro_dlpf_hz || c.accel_dlpf_hz != o->accel_dlpf_hz;
    const int mag_void = c.mag_measuring != o->mag_measuring || c.mag_period_ns != o->mag_period_ns ||
                         c.mag_t0_ns != o->mag_t0_ns;
    c.epoch = o->epoch + 1u;
    hw->config = c;
    if (imu_void) {
        hw->config_at = hw->now;
        hw->imu_count = 0;
        hw->imu_head = 0;
        hw->imu_next_k = grid_after(c.imu_t0_ns, c.imu_period_ns, hw->now);
    }
    if (mag_void) {
        hw->mag_count = 0;
        hw->mag_head = 0;
        if (c.mag_measuring) {
            hw->mag_next_k = grid_after(c.mag_t0_ns, c.mag_period_ns, hw->now);
        }
    }
}

static void fifo_put(struct emu_hw *hw, uint8_t byte)
{
    if (hw->fifo_count == sizeof hw->fifo) {
        hw->n.fifo_bytes_lost++;
        hw->mpu[MPU9250_INT_STATUS] |= MPU9250_INT_FIFO_OFLOW;
        if (hw->mpu[MPU9250_CONFIG] & MPU9250_CONFIG_FIFO_MODE) {
            return; /* FIFO_MODE 1: refused */
        }
        hw->fifo_head = (uint16_t)((hw->fifo_head + 1u) % sizeof hw->fifo); /* 0: the oldest goes */
        hw->fifo_count--;
    }
    hw->fifo[(hw->fifo_head + hw->fifo_count) % sizeof hw->fifo] = byte;
    hw->fifo_count++;
}

static uint8_t fifo_pop(struct emu_hw *hw)
{
    if (hw->fifo_count == 0) {
        hw->n.fifo_empty_reads++;
        return hw->fifo_last; /* register map 4.31: the last byte read, until new data comes */
    }
    const uint8_t b = hw->fifo[hw->fifo_head];
    hw->fifo_last = b;
    hw->fifo_head = (uint16_t)((hw->fifo_head + 1u) % sizeof hw->fifo);
    hw->fifo_count--;
    return b;
}

static void put_be16(uint8_t *p, int16_t v)
{
    const uint16_t u = (uint16_t)v;
    p[0] = (uint8_t)(u >> 8);
    p[1] = (uint8_t)u;
}

static void imu_take(struct emu_hw *hw, const struct emu_imu_input *s)
{
    const struct emu_chip_config *c = &hw->config;
    uint8_t *d = &hw->mpu[MPU9250_ACCEL_XOUT_H];
    for (int i = 0; i < 3; i++) {
        put_be16(&d[2 * i], adc(s->accel[i] / c->accel_scale, -32768, 32767));
        put_be16(&d[8 + 2 * i], adc(s->gyro[i] / c->gyro_scale, -32768, 32767));
    }
    put_be16(&d[6], adc((s->temp_c - (double)RAZOR_TEMP_OFFSET_DEGC) / RAZOR_TEMP_SCALE, -32768, 32767));
    hw->mpu[MPU9250_INT_STATUS] |= MPU9250_INT_RAW_RDY;
    hw->n.imu_samples++;
    /* the FIFO_EN register decides what the chip writes (USER_CTRL FIFO_EN only the serial side) */
    const uint8_t en = hw->mpu[MPU9250_FIFO_EN];
    /* in register order: accel (0x3B-0x40), temperature (0x41-0x42), gyro x, y, z */
    if (en & MPU9250_FIFO_ACCEL) {
        for (int i = 0; i < 6; i++) {
            fifo_put(hw, d[i]);
        }
    }
    const uint8_t bits[4] = {MPU9250_FIFO_TEMP, MPU9250_FIFO_GYRO_X, MPU9250_FIFO_GYRO_Y, MPU9250_FIFO_GYRO_Z};
    for (int k = 0; k < 4; k++) {
        if (en & bits[k]) {
            fifo_put(hw, d[6 + 2 * k]);
            fifo_put(hw, d[7 + 2 * k]);
        }
    }
    if ((hw->mpu[MPU9250_INT_ENABLE] & MPU9250_INT_RAW_RDY) && hw->irq) {
        hw->n.int_pulses++;
        const int64_t jitter = hw->opt.ideal ? 0 : (int64_t)(rng_next(hw) % (EMU_IRQ_JITTER_NS + 1));
        const int64_t latency = hw->opt.ideal ? 0 : EMU_IRQ_LATENCY_NS + jitter;
        hw->irq(hw->irq_ctx, hw->now + latency);
    }
}

static void mpu_write(struct emu_hw *hw, uint8_t reg, uint8_t value)
{
    switch (reg) {
    case MPU9250_WHO_AM_I:
    case MPU9250_INT_STATUS:
    case MPU9250_FIFO_COUNTH:
    case MPU9250_FIFO_COUNTL:
        return; /* read-only */
    case MPU9250_FIFO_R_W:
        fifo_put(hw, value);
        return;
    case MPU9250_PWR_MGMT_1:
        if (value & MPU9250_H_RESET) {
            mpu_reset(hw); /* every register to its reset value; the bit clears itself */
        } else {
            hw->mpu[reg] = value;
        }
        return;
    case MPU9250_USER_CTRL:
        if (value & MPU9250_USER_FIFO_RST) {
            if (hw->mpu[MPU9250_FIFO_EN] & 0xF8u) {
                hw->n.fifo_reset_violations++; /* the chip may be writing a sample */
            }
            hw->fifo_head = 0;
            hw->fifo_count = 0;
        }
        if (value & MPU9250_USER_SIG_COND_RST) {
            memset(&hw->mpu[MPU9250_ACCEL_XOUT_H], 0, 14);
        }
        hw->mpu[reg] = value & (uint8_t)~0x07u; /* FIFO_RST, I2C_MST_RST, SIG_COND_RST clear themselves */
        return;
    case MPU9250_SIGNAL_PATH_RESET:
        return; /* self-clearing */
    default:
        if (reg >= MPU9250_ACCEL_XOUT_H && reg <= 0x60) {
            return; /* sensor and external sensor data: read-only */
        }
        hw->mpu[reg] = value;
        return;
    }
}

static uint8_t mpu_read(struct emu_hw *hw, uint8_t reg)
{
    switch (reg) {
    case MPU9250_INT_STATUS: {
        const uint8_t v = hw->mpu[reg];
        hw->mpu[reg] = 0; /* cleared by reading (INT_ANYRD_2CLEAR 0) */
        return v;
    }
    case MPU9250_FIFO_COUNTH:
        hw->count_latch = (uint8_t)hw->fifo_count; /* reading COUNTH latches both */
        return (uint8_t)(hw->fifo_count >> 8);
    case MPU9250_FIFO_COUNTL:
        return hw->count_latch;
    case MPU9250_FIFO_R_W:
        return fifo_pop(hw);
    default:
        return hw->mpu[reg & 0x7F];
    }
}

/* ---- AK8963 ------------------------------------------------------------------------------- */

static void ak_write(struct emu_hw *hw, uint8_t reg, uint8_t value)
{
    switch (reg) {
    case AK8963_CNTL1: {
        const uint8_t old = hw->ak[reg] & AK8963_MODE_MASK;
        const uint8_t mode = value & AK8963_MODE_MASK;
        if (old != AK8963_MODE_POWER_DOWN && mode != AK8963_MODE_POWER_DOWN && mode != old) {
            hw->n.ak_mode_violations++; /* the datasheet asks for power-down in between */
        }
        hw->ak[reg] = value & 0x1F;
        hw->ak[AK8963_ST2] = (uint8_t)((hw->ak[AK8963_ST2] & ~AK8963_ST2_BITM) |
                                       ((value & AK8963_CNTL1_BIT16) ? AK8963_ST2_BITM : 0u));
        return;
    }
    case AK8963_CNTL2:
        if (value & AK8963_CNTL2_SRST) {
            ak_reset(hw);
        }
        return;
    case 0x0C: /* ASTC */
    case 0x0F: /* I2CDIS */
        hw->ak[reg] = value;
        return;
    default:
        return; /* read-only */
    }
}

static uint8_t ak_read(struct emu_hw *hw, uint8_t reg)
{
    if (reg >= sizeof hw->ak) {
        return 0;
    }
    if (reg >= AK8963_ASAX) {
        const int fuse = (hw->ak[AK8963_CNTL1] & AK8963_MODE_MASK) == AK8963_MODE_FUSE_ROM;
        return fuse ? hw->opt.asa[reg - AK8963_ASAX] : 0;
    }
    const uint8_t v = hw->ak[reg];
    if (reg >= AK8963_HXL && reg <= AK8963_ST2) {
        hw->ak[AK8963_ST1] &= (uint8_t)~(AK8963_ST1_DRDY | AK8963_ST1_DOR); /* the read has begun */
    }
    return v;
}

static void mag_take_input(struct emu_hw *hw, const struct emu_mag_input *s)
{
    if (!hw->config.mag_measuring) {
        return;
    }
    const int bits16 = hw->config.mag_bits == 16;
    const double resolution = bits16 ? RAZOR_MAG_UT_16 : RAZOR_MAG_UT_14; /* uT per LSB */
    const int32_t limit = bits16 ? RAZOR_MAG_MAX_16 : RAZOR_MAG_MAX_14;
    const double sum = fabs(s->field_ut[0]) + fabs(s->field_ut[1]) + fabs(s->field_ut[2]);
    const int hofl = s->overflow || sum >= AK8963_OVERFLOW_UT ||
                     (hw->opt.mag_overflow_rate > 0.0 && rng_uniform(hw) < hw->opt.mag_overflow_rate);
    for (int i = 0; i < 3; i++) {
        /* the raw output, before the sensitivity adjustment the firmware applies */
        const double counts = s->field_ut[i] / (resolution * mag_adjustment(hw->opt.asa[i]));
        const uint16_t u = (uint16_t)adc(counts, -limit, limit);
        hw->ak[AK8963_HXL + 2 * i] = (uint8_t)u;
        hw->ak[AK8963_HXL + 2 * i + 1] = (uint8_t)(u >> 8);
    }
    if (hw->ak[AK8963_ST1] & AK8963_ST1_DRDY) {
        hw->ak[AK8963_ST1] |= AK8963_ST1_DOR;
        hw->n.mag_overruns++;
    }
    hw->ak[AK8963_ST1] |= AK8963_ST1_DRDY;
    hw->ak[AK8963_ST2] = (uint8_t)((bits16 ? AK8963_ST2_BITM : 0u) | (hofl ? AK8963_ST2_HOFL : 0u));
    hw->n.mag_samples++;
    if (hofl) {
        hw->n.mag_overflows++;
    }
}

/* ---- the bus ------------------------------------------------------------------------------ */

static int ak_reachable(const struct emu_hw *hw)
{
    return hw->opt.mag_fault != EMU_CHIP_ABSENT && (hw->mpu[MPU9250_INT_PIN_CFG] & MPU9250_BYPASS_EN) &&
           !(hw->mpu[MPU9250_USER_CTRL] & MPU9250_USER_I2C_MST_EN);
}

/* The bus moves on by `periods` SCL periods; the chips take what is due meanwhile. */
/* ---- the I2C bus: one transfer at a time, each byte at its own time ------------------------ */

/* The bus time of `periods` SCL periods (none on ideal hardware). */
static int64_t bus_periods(const struct emu_hw *hw, int periods)
{
    return hw->opt.ideal ? 0 : (int64_t)periods * EMU_I2C_BIT_NS;
}

/* The transfer's next event: after a write or a read, what comes next. */
static void xfer_after_writes(struct emu_hw *hw)
{
    struct emu_i2c *x = &hw->xfer;
    if (x->rx_len && x->done >= x->stop) {
        memset(x->rx, 0xFF, x->rx_len);
        x->phase = EMU_I2C_STOP;
        x->at += bus_periods(hw, 1);
    } else if (x->rx_len) {
        x->phase = EMU_I2C_READ;
        x->index = 0;
        x->at += bus_periods(hw, x->tx_len ? 1 + 9 : 0); /* a repeated START and the address again */
    } else {
        x->phase = EMU_I2C_STOP;
        x->at += bus_periods(hw, 1);
    }
}

/* The event due at x->at, the chips having taken what was due by then. */
static void xfer_event(struct emu_hw *hw)
{
    struct emu_i2c *x = &hw->xfer;
    switch (x->phase) {
    case EMU_I2C_ADDRESS: /* START, the address and its ACK are over */
        if (!x->mpu && !x->ak) {
            x->result = HAL_I2C_NACK_ADDRESS;
        } else if (x->stop == 0) {
            x->result = HAL_I2C_NACK_ADDRESS;
        } else {
            x->done = 1;
            x->index = 0;
            if (x->tx_len && x->done < x->stop) {
                x->phase = EMU_I2C_WRITE;
                x->at += bus_periods(hw, 9);
            } else {
                xfer_after_writes(hw);
            }
            return;
        }
        x->phase = EMU_I2C_STOP;
        x->at += bus_periods(hw, 1);
        return;
    case EMU_I2C_WRITE: { /* the byte takes effect at its ACK */
        uint8_t *ptr = x->mpu ? &hw->mpu_ptr : &hw->ak_ptr;
        const size_t i = x->index;
        if (i == 0) {
            *ptr = x->tx[0];
        } else if (x->mpu) {
            mpu_write(hw, *ptr, x->tx[i]);
            *ptr = (uint8_t)((*ptr + 1u) & 0x7Fu);
            chip_update(hw);
        } else {
            ak_write(hw, *ptr, x->tx[i]);
            *ptr = (uint8_t)(*ptr + 1u);
            chip_update(hw);
        }
        x->index++;
        x->done++;
        if (x->index < x->tx_len && x->done < x->stop) {
            x->at += bus_periods(hw, 9);
        } else {
            xfer_after_writes(hw);
        }
        return;
    }
    case EMU_I2C_READ: { /* a byte is what the register holds as its first clock starts */
        uint8_t *ptr = x->mpu ? &hw->mpu_ptr : &hw->ak_ptr;
        const size_t i = x->index++;
        if (x->done >= x->stop) { /* broken off: the rest reads as the bus idles, high */
            x->rx[i] = 0xFF;
        } else {
            if (x->mpu) {
                x->rx[i] = mpu_read(hw, *ptr);
                if (*ptr != MPU9250_FIFO_R_W) {
                    *ptr = (uint8_t)((*ptr + 1u) & 0x7Fu);
                }
            } else {
                x->rx[i] = ak_read(hw, *ptr);
                *ptr = (uint8_t)(*ptr + 1u);
            }
            x->done++;
            x->at += bus_periods(hw, 9);
        }
        if (x->index == x->rx_len) {
            x->phase = EMU_I2C_STOP;
            x->at += bus_periods(hw, 1);
        }
        return;
    }
    case EMU_I2C_STOP:
        if (x->result == HAL_I2C_BUSY) {
            x->result = x->stop <= x->tx_len + x->rx_len ? HAL_I2C_ERROR : HAL_I2C_OK;
        }
        if (!hw->opt.ideal) {
            hw->bus_free = x->at + EMU_I2C_BUF_NS;
            hw->n.i2c_busy_ns += (uint64_t)(x->at - x->began);
        }
        x->active = 0;
        chip_update(hw);
        return;
    }
}

/* The bus sticks (a slave holds SDA low): at the start of each i2c_stuck window. A transfer under
 * way then never ends; none can start until the bus is recovered after the window. */
static int64_t next_stuck_at(const struct emu_hw *hw)
{
    if (hw->opt.i2c_stuck_period_ns <= 0 || hw->bus_stuck) {
        return INT64_MAX;
    }
    const int64_t k = hw->stuck_windows + 1;
    return k * hw->opt.i2c_stuck_period_ns;
}

static void bus_sticks(struct emu_hw *hw, int64_t at)
{
    hw->stuck_windows++;
    hw->bus_stuck = 1;
    hw->stuck_until = at + hw->opt.i2c_stuck_ns;
    hw->n.i2c_stuck++;
}

int emu_hw_i2c_start(struct emu_hw *hw, uint8_t address, const uint8_t *tx, size_t tx_len, uint8_t *rx,
                     size_t rx_len)
{
    struct emu_i2c *x = &hw->xfer;
    if (x->active || tx_len > EMU_I2C_TX_MAX) {
        return HAL_I2C_ERROR;
    }
    hw->n.i2c_transfers++;
    hw->n.i2c_bytes += 1u + tx_len + rx_len + (tx_len && rx_len ? 1u : 0u);
    memset(x, 0, sizeof *x);
    x->active = 1;
    x->result = HAL_I2C_BUSY;
    memcpy(x->tx, tx, tx_len);
    x->tx_len = tx_len;
    x->rx = rx;
    x->rx_len = rx_len;
    x->mpu = address == MPU9250_ADDRESS && hw->opt.imu_fault != EMU_CHIP_ABSENT;
    x->ak = address == AK8963_ADDRESS && ak_reachable(hw);
    /* an injected fault breaks the transfer off at a random byte: at the address byte nothing
     * happens; later, what was written or read before it has happened */
    x->stop = tx_len + rx_len + 1;
    if ((x->mpu || x->ak) && hw->opt.i2c_error_rate > 0.0 && rng_uniform(hw) < hw->opt.i2c_error_rate) {
        hw->n.i2c_errors++;
        x->stop = (size_t)(rng_next(hw) % (uint64_t)(tx_len + rx_len + 1));
    }
    x->began = hw->now > hw->bus_free || hw->opt.ideal ? hw->now : hw->bus_free;
    x->phase = EMU_I2C_ADDRESS;
    x->at = x->began + bus_periods(hw, 1 + 9); /* START, the address and its ACK */
    /* its STOP's end, as the events below will come out */
    int periods = 1 + 9 + 1;
    if ((x->mpu || x->ak) && x->stop > 0) {
        const size_t writes = tx_len < x->stop - 1 ? tx_len : x->stop - 1;
        const size_t done = 1 + writes;
        periods += 9 * (int)writes;
        if (rx_len && done < x->stop) {
            const size_t reads = rx_len < x->stop - done ? rx_len : x->stop - done;
            periods += (tx_len ? 1 + 9 : 0) + 9 * (int)reads;
        }
    }
    x->end = x->began + bus_periods(hw, periods);
    if (hw->opt.ideal) { /* no bus time: it is over as it starts */
        while (x->active) {
            xfer_event(hw);
        }
    }
    return HAL_I2C_BUSY;
}

int emu_hw_i2c_poll(const struct emu_hw *hw)
{
    return hw->xfer.result;
}

int64_t emu_hw_i2c_end(const struct emu_hw *hw)
{
    return hw->xfer.active && !hw->bus_stuck ? hw->xfer.end : INT64_MAX;
}

void emu_hw_i2c_abort(struct emu_hw *hw)
{
    struct emu_i2c *x = &hw->xfer;
    if (x->active) {
        hw->n.i2c_aborts++;
        x->active = 0;
        x->result = HAL_I2C_ERROR;
        hw->bus_free = hw->now + EMU_I2C_BUF_NS;
    }
}

int emu_hw_i2c_recover(struct emu_hw *hw)
{
    emu_hw_i2c_abort(hw);
    /* nine clocks and a STOP, bit-banged at 100 kHz (the board layer's GPIO loop): the bus clear of
     * the I2C-bus specification (NXP UM10204 rev. 6, 3.1.16: a slave holding SDA low lets go
     * within nine clocks); a slave that stays stuck (the i2c_stuck window) does not */
    hw->n.i2c_recoveries++;
    emu_hw_advance(hw, hw->now + (9 + 1) * EMU_I2C_RECOVER_BIT_NS);
    if (hw->bus_stuck && hw->now >= hw->stuck_until) {
        hw->bus_stuck = 0; /* the slave has let go; its byte clocked out */
        const uint64_t stuck = (uint64_t)(hw->now - (hw->stuck_until - hw->opt.i2c_stuck_ns));
        if (stuck > hw->n.i2c_stuck_ns_max) {
            hw->n.i2c_stuck_ns_max = stuck;
        }
    }
    hw->bus_free = hw->now + EMU_I2C_BUF_NS;
    return !hw->bus_stuck;
}

int emu_hw_i2c(struct emu_hw *hw, uint8_t address, const uint8_t *tx, size_t tx_len, uint8_t *rx, size_t rx_len)
{
    if (emu_hw_i2c_start(hw, address, tx, tx_len, rx, rx_len) != HAL_I2C_BUSY) {
        return HAL_I2C_ERROR;
    }
    while (hw->xfer.active && !hw->bus_stuck) {
        emu_hw_advance(hw, hw->xfer.at);
    }
    if (hw->xfer.active) {
        emu_hw_i2c_abort(hw);
    }
    return hw->xfer.result;
}

uint8_t emu_hw_peek(const struct emu_hw *hw, uint8_t address, uint8_t reg)
{
    if (address == AK8963_ADDRESS) {
        if (reg >= AK8963_ASAX && reg < AK8963_ASAX + 3) {
            return hw->opt.asa[reg - AK8963_ASAX];
        }
        return reg < sizeof hw->ak ? hw->ak[reg] : 0;
    }
    if (reg == MPU9250_FIFO_COUNTH) {
        return (uint8_t)(hw->fifo_count >> 8);
    }
    if (reg == MPU9250_FIFO_COUNTL) {
        return (uint8_t)hw->fifo_count;
    }
    return hw->mpu[reg & 0x7F];
}

/* ---- time and samples --------------------------------------------------------------------- */

void emu_hw_init(struct emu_hw *hw, const struct emu_options *opt)
{
    memset(hw, 0, sizeof *hw);
    hw->opt = *opt;
    hw->rng = opt->seed ^ 0x52415A4F52ull; /* "RAZOR" */
    hw->now = opt->start_usec * 1000;
    hw->boot_at = 0;
    hw->isr_at = -1;
    hw->usb_connected = 1;
    hw->host_reading = 1;
    hw->usb_frame = -1;
    mpu_reset(hw);
    ak_reset(hw);
    chip_update(hw);
    hw->rcause = HAL_RESET_POWER_ON;
    hw->wdt.deadline = INT64_MAX;
}

/* ---- the watchdog and the reset controller ------------------------------------------------- */

static int64_t wdt_period_ns(const struct emu_hw *hw)
{
    return (int64_t)llround((double)hw->wdt.cycles * 1e9 / (EMU_WDT_HZ * (1.0 + hw->wdt.ulp_ppm * 1e-6)));
}

void emu_hw_wdt_start(struct emu_hw *hw, uint32_t timeout_ms)
{
    uint32_t per = 0;
    while (per < EMU_WDT_PER_MAX && (8u << per) * 1000.0 < timeout_ms * EMU_WDT_HZ) {
        per++; /* the shortest period at least as long as asked */
    }
    hw->wdt.cycles = 8u << per;
    hw->wdt.running = 1;
    hw->wdt.starts++;
    hw->wdt.deadline = hw->now + wdt_period_ns(hw);
}

void emu_hw_wdt_clear(struct emu_hw *hw)
{
    hw->wdt.clears++;
    if (hw->wdt.running) {
        hw->wdt.deadline = hw->now + wdt_period_ns(hw);
    }
}

uint8_t emu_hw_reset_cause(const struct emu_hw *hw)
{
    return hw->rcause;
}

void emu_hw_mcu_reset(struct emu_hw *hw, uint8_t cause)
{
    usb_device_reset(hw);
    hw->rcause = cause;
    hw->boot_at = hw->now;
    hw->wdt.running = 0;
    hw->wdt.deadline = INT64_MAX;
}

void emu_hw_mpu_power_on(struct emu_hw *hw)
{
    mpu_reset(hw);
    hw->count_latch = 0;
    hw->fifo_last = 0;
    chip_update(hw);
}

void emu_hw_power_cycle(struct emu_hw *hw)
{
    mpu_reset(hw);
    ak_reset(hw);
    hw->count_latch = 0;
    hw->fifo_last = 0;
    chip_update(hw);
    emu_hw_mcu_reset(hw, HAL_RESET_BOD33);
}

void emu_hw_set_irq(struct emu_hw *hw, emu_irq_fn fn, void *ctx)
{
    hw->irq = fn;
    hw->irq_ctx = ctx;
}

void emu_hw_set_isr_time(struct emu_hw *hw, int64_t at_ns)
{
    hw->isr_at = at_ns;
}

uint32_t emu_hw_micros(const struct emu_hw *hw)
{
    const int64_t t = hw->isr_at >= 0 ? hw->isr_at : hw->now;
    return (uint32_t)(uint64_t)((t - hw->boot_at) / 1000);
}

size_t emu_hw_push_imu(struct emu_hw *hw, const struct emu_imu_input *in, size_t n)
{
    const struct emu_chip_config *c = &hw->config;
    size_t k = 0;
    for (; k < n && hw->imu_count < EMU_IMU_QUEUE; k++) {
        hw->imu_q[(hw->imu_head + hw->imu_count) % EMU_IMU_QUEUE] = in[k];
        hw->imu_count++;
        hw->imu_next_k = llround((double)(in[k].time_ns - c->imu_t0_ns) / c->imu_period_ns) + 1;
    }
    return k;
}

size_t emu_hw_push_mag(struct emu_hw *hw, const struct emu_mag_input *in, size_t n)
{
    const struct emu_chip_config *c = &hw->config;
    size_t k = 0;
    for (; k < n && hw->mag_count < EMU_MAG_QUEUE; k++) {
        hw->mag_q[(hw->mag_head + hw->mag_count) % EMU_MAG_QUEUE] = in[k];
        hw->mag_count++;
        hw->mag_next_k = llround((double)(in[k].time_ns - c->mag_t0_ns) / c->mag_period_ns) + 1;
    }
    return k;
}

/* The next grid index a chip's source owes: after a pause, the first after now. */
static int64_t owed_index(const struct emu_hw *hw, int which)
{
    const struct emu_chip_config *c = &hw->config;
    if (which == 2) {
        const int64_t k = hw->mag_next_k;
        return grid_time(c->mag_t0_ns, c->mag_period_ns, k) > hw->now || hw->mag_count
                   ? k : grid_after(c->mag_t0_ns, c->mag_period_ns, hw->now);
    }
    const int64_t k = hw->imu_next_k;
    return grid_time(c->imu_t0_ns, c->imu_period_ns, k) > hw->now || hw->imu_count
               ? k : grid_after(c->imu_t0_ns, c->imu_period_ns, hw->now);
}

size_t emu_hw_owed_times(const struct emu_hw *hw, int which, size_t count, int64_t *out)
{
    const struct emu_chip_config *c = &hw->config;
    const int64_t t0 = which == 2 ? c->mag_t0_ns : c->imu_t0_ns;
    const double period = which == 2 ? c->mag_period_ns : c->imu_period_ns;
    if (period <= 0.0) {
        return 0;
    }
    const int64_t k = owed_index(hw, which);
    for (size_t i = 0; i < count; i++) {
        out[i] = grid_time(t0, period, k + (int64_t)i);
    }
    return count;
}

int emu_hw_owed(const struct emu_hw *hw, int64_t until)
{
    const struct emu_chip_config *c = &hw->config;
    if (hw->source_paused) {
        return 0;
    }
    int owed = 0;
    if (c->imu_sampling && grid_time(c->imu_t0_ns, c->imu_period_ns, owed_index(hw, 1)) <= until) {
        owed |= 1;
    }
    if (c->mag_measuring && grid_time(c->mag_t0_ns, c->mag_period_ns, owed_index(hw, 2)) <= until) {
        owed |= 2;
    }
    return owed;
}

int64_t emu_hw_next_sample(const struct emu_hw *hw)
{
    int64_t t = INT64_MAX;
    if (hw->imu_count) {
        t = hw->imu_q[hw->imu_head].time_ns;
    }
    if (hw->mag_count && hw->mag_q[hw->mag_head].time_ns < t) {
        t = hw->mag_q[hw->mag_head].time_ns;
    }
    return t;
}

static void usb_service(struct emu_hw *hw);

void emu_hw_advance(struct emu_hw *hw, int64_t t)
{
    for (;;) {
        const int64_t ti = hw->imu_count ? hw->imu_q[hw->imu_head].time_ns : INT64_MAX;
        const int64_t tm = hw->mag_count ? hw->mag_q[hw->mag_head].time_ns : INT64_MAX;
        const int64_t next = ti < tm ? ti : tm;
        /* the bus's events after the samples due at the same time (a byte's effect follows them) */
        const int64_t tx = hw->xfer.active && !hw->bus_stuck ? hw->xfer.at : INT64_MAX;
        const int64_t ts = next_stuck_at(hw);
        const int64_t bus = tx < ts ? tx : ts;
        if (bus < next && bus <= t) {
            if (bus > hw->now) {
                hw->now = bus;
            }
            if (ts <= tx) {
                bus_sticks(hw, ts);
            } else {
                xfer_event(hw);
            }
            continue;
        }
        if (next > t) {
            break;
        }
        if (next > hw->now) {
            hw->now = next;
        }
        if (ti <= tm) {
            const struct emu_imu_input s = hw->imu_q[hw->imu_head];
            hw->imu_head = (uint16_t)((hw->imu_head + 1u) % EMU_IMU_QUEUE);
            hw->imu_count--;
            if (hw->config.imu_sampling) {
                imu_take(hw, &s); /* its interrupt may run here */
            }
        } else {
            mag_take_input(hw, &hw->mag_q[hw->mag_head]);
            hw->mag_head = (uint16_t)((hw->mag_head + 1u) % EMU_MAG_QUEUE);
            hw->mag_count--;
        }
    }
    if (t > hw->now) {
        const struct emu_chip_config *c = &hw->config;
        /* a sample due by t that the source never gave: the run loop should have asked for it
         * (samples voided by a configuration change within a pass are not given again) */
        if (!hw->source_paused && c->imu_sampling && !hw->imu_count && hw->config_at + 20000000 < hw->now &&
            grid_time(c->imu_t0_ns, c->imu_period_ns, hw->imu_next_k) <= t &&
            grid_time(c->imu_t0_ns, c->imu_period_ns, hw->imu_next_k) > hw->now) {
            hw->n.source_underruns++;
        }
        hw->now = t;
    }
    usb_service(hw);
}

/* ---- USB ---------------------------------------------------------------------------------- */

size_t emu_hw_usb_read(struct emu_hw *hw, uint8_t *buf, size_t cap)
{
    size_t k = 0;
    while (k < cap && hw->rx_len) {
        buf[k++] = hw->rx[hw->rx_head];
        hw->rx_head = (hw->rx_head + 1u) % EMU_USB_RX;
        hw->rx_len--;
    }
    return k;
}

static uint64_t host_room(const struct emu_hw *hw)
{
    const uint64_t cap = hw->host_reading ? EMU_USB_HOST_BYTES : EMU_USB_THROTTLE;
    return hw->host_held < cap ? cap - hw->host_held : 0;
}

static struct emu_usb_frame *frame_at(struct emu_hw *hw, uint32_t k)
{
    return &hw->frames[(hw->frames_head + k) % EMU_USB_TX_FRAMES];
}

/* When the host collects the packet in the IN bank (INT64_MAX: not while its buffers are full). */
static int64_t usb_collect_time(struct emu_hw *hw)
{
    const uint64_t room = host_room(hw);
    if (room < EMU_USB_PACKET) { /* its driver asks only with a whole packet's room: not even a ZLP */
        return INT64_MAX;
    }
    if (hw->opt.ideal) {
        return hw->ep_ready;
    }
    int64_t t = hw->ep_ready > hw->usb_bus_free ? hw->ep_ready : hw->usb_bus_free;
    if (t / EMU_USB_FRAME_NS == hw->usb_frame && hw->usb_frame_packets >= EMU_USB_PACKETS_PER_FRAME) {
        t = (hw->usb_frame + 1) * EMU_USB_FRAME_NS; /* this frame's bulk time is used up */
    }
    return t + (int64_t)(hw->ep_len + EMU_USB_PACKET_OVERHEAD) * 8 * EMU_USB_BIT_NS;
}

static void usb_collect(struct emu_hw *hw, int64_t at)
{
    if (at / EMU_USB_FRAME_NS != hw->usb_frame) {
        hw->usb_frame = at / EMU_USB_FRAME_NS;
        hw->usb_frame_packets = 0;
    }
    hw->usb_frame_packets++;
    hw->usb_bus_free = at;
    hw->resolved += hw->ep_len;
    hw->host_held += hw->ep_len;
    hw->ep_busy = 0;
    hw->n.usb_packets++;
}

/* The host takes the waiting packet if its time has come. */
static void usb_service(struct emu_hw *hw)
{
    if (hw->ep_busy) {
        const int64_t at = usb_collect_time(hw);
        if (at <= hw->now) {
            usb_collect(hw, at);
        }
    }
}

int emu_hw_usb_state(struct emu_hw *hw)
{
    usb_service(hw);
    if (!hw->usb_connected || hw->usb_reset_unseen) {
        hw->usb_reset_unseen = 0; /* the device has seen the bus reset (or detach) */
        return HAL_USB_NO_HOST;
    }
    return hw->ep_busy ? HAL_USB_BUSY : HAL_USB_FREE;
}

/* Delineate frames in what the firmware put in the bank: a frame is one record once its last byte
 * is in, so the host side hands out whole frames. MAVLink 2 (0xFD): its length from the header,
 * 12 bytes around the payload and 13 more when signed; anything else is one byte of garbage. */
static void usb_frames_of(struct emu_hw *hw, const uint8_t *data, size_t len)
{
    size_t i = 0;
    while (i < len) {
        struct emu_usb_parse *p = &hw->parse;
        if (p->got < 10) {
            if (p->got == 0 && data[i] != 0xFD) {
                p->left = 1; /* garbage: a record of its own */
                p->msgid = UINT32_MAX;
            } else {
                p->header[p->got++] = data[i++];
                if (p->got < 10) {
                    continue;
                }
                p->msgid = p->header[7] | ((uint32_t)p->header[8] << 8) | ((uint32_t)p->header[9] << 16);
                p->left = (uint32_t)p->header[1] + 2u + ((p->header[2] & 1u) ? 13u : 0u);
            }
        }
        const size_t take = len - i < p->left ? len - i : p->left;
        i += take;
        p->left -= (uint32_t)take;
        if (p->left == 0) {
            struct emu_usb_frame *f = frame_at(hw, hw->frames_count++);
            f->end = hw->tx_written - len + i;
            f->msgid = p->msgid;
            f->cut = 0;
            p->got = 0;
        }
    }
}

/* The USB device is reset (the MCU restarts, or the cable goes): the packet in the bank never
 * reaches the host, and neither does the rest of a frame the firmware had begun. The frames it
 * cuts stay records, marked cut, of what did reach the host: a frame the firmware had put in the
 * bank whole keeps its message id (the firmware counts it sent), one it had begun is garbage (the
 * firmware counts its sample as still pending, lost with it). */
static void usb_device_reset(struct emu_hw *hw)
{
    usb_service(hw);
    if (hw->ep_busy) {
        for (uint32_t k = hw->frames_count; k-- > 0;) {
            struct emu_usb_frame *f = frame_at(hw, k);
            if (f->end <= hw->resolved) {
                break;
            }
            f->end = hw->resolved;
            f->cut = 1;
            hw->n.usb_cut_frames++;
        }
        hw->tx_written = hw->resolved;
        hw->ep_busy = 0;
        hw->ep_len = 0;
        hw->n.usb_lost_packets++;
    }
    if (hw->parse.got > 0) {
        const uint64_t start = hw->frames_count ? frame_at(hw, hw->frames_count - 1)->end : hw->tx_taken;
        if (hw->tx_written > start) {
            struct emu_usb_frame *f = frame_at(hw, hw->frames_count++);
            f->end = hw->tx_written;
            f->msgid = UINT32_MAX;
            f->cut = 1;
            hw->n.usb_cut_frames++;
        }
        hw->parse.got = 0;
        hw->parse.left = 0;
    }
}

int64_t emu_hw_usb_send(struct emu_hw *hw, const uint8_t *data, size_t len)
{
    usb_service(hw);
    if (!hw->usb_connected || hw->ep_busy || len == 0 || len > EMU_USB_CHUNK ||
        len > EMU_USB_TX - (hw->tx_written - hw->tx_taken) || hw->frames_count + len > EMU_USB_TX_FRAMES) {
        hw->n.usb_refused_sends++; /* the board layer broke hal.h's contract (or its host went) */
        return -1;
    }
    for (size_t i = 0; i < len; i++) {
        hw->tx[(hw->tx_written + i) % EMU_USB_TX] = data[i];
    }
    hw->tx_written += len;
    usb_frames_of(hw, data, len);
    hw->ep_busy = 1;
    hw->ep_len = (uint32_t)len;
    hw->ep_ready = hw->now;
    hw->n.usb_tx_bytes += len;
    if (hw->opt.ideal) {
        usb_collect(hw, hw->now);
    }
    return (int64_t)len;
}

int64_t emu_hw_usb_drain(struct emu_hw *hw, int64_t timeout_ns)
{
    const int64_t from = hw->now;
    usb_service(hw);
    if (hw->ep_busy) {
        const int64_t at = usb_collect_time(hw);
        emu_hw_advance(hw, at <= from + timeout_ns ? at : from + timeout_ns);
    }
    return hw->now - from;
}

size_t emu_hw_usb_take(struct emu_hw *hw, uint8_t *out, size_t cap, uint32_t *ends, uint32_t *msgids,
                       uint8_t *cut, size_t max_frames, size_t *frames)
{
    size_t taken = 0;
    size_t k = 0;
    while (hw->frames_count && k < max_frames) {
        const struct emu_usb_frame *f = frame_at(hw, 0);
        if (f->end > hw->resolved) {
            break; /* a packet of it is still on its way */
        }
        const size_t len = (size_t)(f->end - hw->tx_taken);
        if (taken + len > cap) {
            break;
        }
        for (size_t i = 0; i < len; i++) {
            out[taken + i] = hw->tx[(hw->tx_taken + i) % EMU_USB_TX];
        }
        hw->host_held -= len;
        hw->tx_taken = f->end;
        taken += len;
        ends[k] = (uint32_t)taken;
        msgids[k] = f->msgid;
        cut[k] = f->cut;
        k++;
        hw->frames_head = (hw->frames_head + 1u) % EMU_USB_TX_FRAMES;
        hw->frames_count--;
    }
    *frames = k;
    usb_service(hw); /* room again: a waiting packet may go */
    return taken;
}

void emu_hw_usb_host_reading(struct emu_hw *hw, int reading)
{
    hw->host_reading = reading != 0;
}

size_t emu_hw_usb_give(struct emu_hw *hw, const uint8_t *data, size_t len)
{
    size_t k = 0;
    for (; k < len && hw->rx_len < EMU_USB_RX; k++) {
        hw->rx[(hw->rx_head + hw->rx_len) % EMU_USB_RX] = data[k];
        hw->rx_len++;
    }
    hw->n.usb_rx_bytes += k;
    return k;
}

int64_t emu_hw_usb_free_at(struct emu_hw *hw)
{
    return hw->ep_busy ? usb_collect_time(hw) : INT64_MAX;
}

int emu_hw_usb_frames_ready(struct emu_hw *hw)
{
    return hw->frames_count && frame_at(hw, 0)->end <= hw->resolved;
}

size_t emu_hw_usb_held_frames(const struct emu_hw *hw, uint32_t msgid)
{
    size_t count = 0;
    for (uint32_t k = 0; k < hw->frames_count; k++) {
        count += hw->frames[(hw->frames_head + k) % EMU_USB_TX_FRAMES].msgid == msgid;
    }
    return count;
}

size_t emu_hw_usb_held(const struct emu_hw *hw)
{
    return (size_t)(hw->tx_written - hw->tx_taken);
}

void emu_hw_set_connected(struct emu_hw *hw, int connected)
{
    if (!connected && hw->usb_connected) {
        usb_device_reset(hw);
        hw->usb_reset_unseen = 1;
        hw->rx_head = 0;
        hw->rx_len = 0;
    }
    hw->usb_connected = connected;
}
