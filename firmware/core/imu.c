#include "imu.h"

#include <stddef.h>
#include <string.h>

#include "hal.h"
#include "mpu9250_regs.h"

static void imu_enter(struct imu *imu, enum imu_state state, uint64_t now)
{
    imu->state = state;
    imu->since = now;
}

/* Start reading len bytes from reg into imu->rx, for op; false when the bus is taken. */
static bool imu_read(struct imu *imu, struct bus *bus, uint64_t now, enum imu_op op, uint8_t reg, size_t len)
{
    return i2c_dev_read(&imu->i2c, bus, now, op, reg, imu->rx, len);
}

static int16_t be16(const uint8_t *b)
{
    int32_t v = ((int32_t)b[0] << 8) | b[1];
    return (int16_t)(v >= 32768 ? v - 65536 : v);
}

/* What the FIFO takes from each sample (IMU_SAMPLE_BYTES): accelerometer, temperature, gyro. */
#define IMU_FIFO_SENSORS \
    (MPU9250_FIFO_TEMP | MPU9250_FIFO_GYRO_X | MPU9250_FIFO_GYRO_Y | MPU9250_FIFO_GYRO_Z | MPU9250_FIFO_ACCEL)

/* The register table for the wanted settings (register map sections in mpu9250_regs.h). */
static void imu_build_table(struct imu *imu)
{
    const struct imu_settings *w = &imu->want;
    imu->built = *w;
    const uint8_t div = (uint8_t)(1000u / w->odr_hz - 1u);
    const uint8_t config = (uint8_t)(MPU9250_CONFIG_FIFO_MODE | (w->dlpf_cfg & MPU9250_CONFIG_DLPF_MASK));
    const uint8_t gyro = (uint8_t)((w->gyro_fs << MPU9250_GYRO_FS_SHIFT) & MPU9250_GYRO_FS_MASK);
    const uint8_t accel = (uint8_t)((w->accel_fs << MPU9250_ACCEL_FS_SHIFT) & MPU9250_ACCEL_FS_MASK);
    const uint8_t accel2 = (uint8_t)(w->a_dlpf_cfg & MPU9250_A_DLPF_MASK);
    const uint8_t fifo = IMU_FIFO_SENSORS;
    const struct imu_reg table[IMU_REG_COUNT] = {
        {MPU9250_PWR_MGMT_1, MPU9250_CLKSEL_AUTO, (uint8_t)~MPU9250_CLKSEL_AUTO},
        {MPU9250_PWR_MGMT_2, 0x00, 0x3F},                       /* every axis on */
        {MPU9250_CONFIG, config, (uint8_t)(0x7F & ~config)},    /* bit 7 reserved */
        {MPU9250_SMPLRT_DIV, div, (uint8_t)~div},
        {MPU9250_GYRO_CONFIG, gyro, (uint8_t)(0xE3 | (MPU9250_GYRO_FS_MASK & ~gyro))},
        {MPU9250_ACCEL_CONFIG, accel, (uint8_t)(0xE0 | (MPU9250_ACCEL_FS_MASK & ~accel))},
        {MPU9250_ACCEL_CONFIG2, accel2, (uint8_t)(MPU9250_ACCEL_FCHOICE_B | (MPU9250_A_DLPF_MASK & ~accel2))},
        {MPU9250_INT_PIN_CFG, MPU9250_BYPASS_EN, (uint8_t)~MPU9250_BYPASS_EN}, /* AK8963 on the bus */
        {MPU9250_INT_ENABLE, MPU9250_INT_RAW_RDY, 0x58},        /* INT pulses at each sample */
        {MPU9250_FIFO_EN, fifo, (uint8_t)~fifo},
        {MPU9250_USER_CTRL, MPU9250_USER_FIFO_EN, MPU9250_USER_I2C_MST_EN | 0x10}, /* 0x10: I2C_IF_DIS */
    };
    for (int i = 0; i < IMU_REG_COUNT; i++) {
        imu->regs[i] = table[i];
    }
}

static bool imu_reg_ok(const struct imu_reg *r, uint8_t value)
{
    return (value & r->set) == r->set && (value & r->clear) == 0;
}

/* The FIFO reset's writes, in order: the chip stops writing the FIFO, reset (the serial side off),
 * the serial side on, the chip's writes on again. */
static const uint8_t FIFO_RESET_WRITES[4][2] = {
    {MPU9250_FIFO_EN, 0x00},
    {MPU9250_USER_CTRL, MPU9250_USER_FIFO_RST},
    {MPU9250_USER_CTRL, MPU9250_USER_FIFO_EN},
    {MPU9250_FIFO_EN, IMU_FIFO_SENSORS},
};

/* Throw away what the FIFO holds, and start over: the reset's next write (from the first after a
 * failed one, at the next pass). */
static void imu_fifo_reset_step(struct imu *imu, struct bus *bus, uint64_t now)
{
    if (imu->step == 3) {
        imu->fifo_on_at = imu->stamps; /* it may or may not write the samples of edges from here */
    }
    (void)i2c_dev_write(&imu->i2c, bus, now, IMU_OP_FIFO_RESET, FIFO_RESET_WRITES[imu->step][0],
                        FIFO_RESET_WRITES[imu->step][1]);
}

/* A write of the reset went through (or not: start over). After the last, the stamps after
 * `matched` are for samples the FIFO will have; what it threw away is counted (unless a new
 * configuration restarted the stream). */
static void imu_fifo_reset_done(struct imu *imu, bool ok)
{
    if (!ok) {
        imu->step = 0;
        return;
    }
    if (++imu->step < 4) {
        return;
    }
    const uint32_t before = imu->fifo_on_at;
    /* every edge before the writes came back on is a sample the FIFO will not give */
    const uint32_t first_unread = imu->matched - imu->unread;
    if (imu->reset_counts_lost) {
        imu->lost_pending += before - first_unread;
        imu->n.lost += before - first_unread;
    }
    imu->matched = before;
    imu->unread = 0;
    imu->take = 0;
    imu->step = 0;
    imu->fifo_reset_pending = false;
}

static void imu_fifo_reset(struct imu *imu)
{
    imu->fifo_reset_pending = true;
    imu->step = 0;
}

/* The FIFO must start over: out of step, full, or a read that broke off. */
static void imu_out_of_step(struct imu *imu)
{
    imu->n.fifo_resets++;
    imu->reset_counts_lost = true;
    imu_fifo_reset(imu);
}

void imu_init(struct imu *imu, const struct imu_settings *want, uint64_t now)
{
    *imu = (struct imu){.i2c = I2C_DEV_INIT(BUS_IMU, MPU9250_ADDRESS)};
    imu->want = *want;
    imu_enter(imu, IMU_RESET, now);
}

void imu_configure(struct imu *imu, const struct imu_settings *want)
{
    imu->want = *want;
    if (imu->state == IMU_RUN) {
        imu->state = IMU_CONFIGURE;
        imu->step = 0;
        imu->restore = false;
    }
}

void imu_restore(struct imu *imu, uint64_t now)
{
    imu->i2c.op = IMU_OP_NONE; /* whatever was under way went with the stuck bus (it gave it up) */
    imu->take = 0;
    if (imu->state == IMU_RUN || imu->state == IMU_CONFIGURE) {
        imu->restore = imu->state == IMU_RUN || imu->restore; /* (not a new configuration) */
        imu->step = 0;
        imu_enter(imu, IMU_CONFIGURE, now);
    } else if (imu->state == IMU_WAIT_RESET) {
        imu->tries = 0;
    } else {
        imu_enter(imu, IMU_RESET, now);
    }
}

/* The table is written and read back: the settings it holds are the chip's; the FIFO starts over. */
static void imu_applied(struct imu *imu, uint64_t now)
{
    imu->applied = imu->built;
    imu->period_us = 1000000u / imu->built.odr_hz;
    imu->check_next = 0;
    imu->check_at = now + RAZOR_REGISTER_CHECK_US;
    /* a new configuration starts the stream again; the same one restored after a stuck bus goes on
     * with it, and what the FIFO reset throws away is lost */
    imu->after_reconfigure = !imu->restore;
    imu->reset_counts_lost = imu->restore;
    imu->restore = false;
    imu->last_count_at = now;
    imu_fifo_reset(imu);
    imu_enter(imu, IMU_RUN, now);
}

/* The table's next transfer: each register written, then each read back. */
static void imu_table_step(struct imu *imu, struct bus *bus, uint64_t now)
{
    if (imu->step == 0) {
        imu_build_table(imu);
    }
    if (imu->step < IMU_REG_COUNT) {
        const struct imu_reg *r = &imu->regs[imu->step];
        (void)i2c_dev_write(&imu->i2c, bus, now, IMU_OP_TABLE, r->reg, r->set);
    } else {
        (void)imu_read(imu, bus, now, IMU_OP_TABLE, imu->regs[imu->step - IMU_REG_COUNT].reg, 1);
    }
}

/* A transfer of the table ended: on to the next, or back through reset. */
static void imu_table_done(struct imu *imu, bool ok, uint64_t now)
{
    if (ok && imu->step >= IMU_REG_COUNT && !imu_reg_ok(&imu->regs[imu->step - IMU_REG_COUNT], imu->rx[0])) {
        imu->n.register_mismatches++;
        ok = false;
    }
    if (!ok) {
        imu->n.resets++;
        imu_enter(imu, IMU_RESET, now);
        return;
    }
    if (++imu->step < 2 * IMU_REG_COUNT) {
        return;
    }
    if (memcmp(&imu->built, &imu->want, sizeof imu->want) != 0) {
        imu->step = 0; /* other settings were asked for meanwhile: their table, from its start */
        return;
    }
    imu_applied(imu, now);
}

/* The oldest edge not matched yet, as 64-bit time. */
static uint64_t imu_oldest_stamp(const struct imu *imu, const struct clock *clock)
{
    return clock_at(clock, imu->stamp[imu->matched % IMU_STAMPS]);
}

/* When the FIFO is next worth a read: at once while samples counted wait; when a stamp says a
 * sample is there (a period less than RAZOR_FIFO_BATCH_US after it, so that at 1 kHz the bus
 * carries two at a time); else after a few periods, in case no edge comes (INT not seen). */
static uint64_t imu_fifo_due(const struct imu *imu, const struct clock *clock)
{
    if (imu->fifo_reset_pending || imu->unread || imu->take) {
        return 0;
    }
    const uint32_t pending = imu->stamps - imu->matched;
    const uint64_t fallback = imu->last_count_at + (uint64_t)RAZOR_FIFO_FALLBACK_PERIODS * imu->period_us;
    if (pending == 0) {
        return fallback;
    }
    if (pending >= RAZOR_IMU_READS_PER_POLL || imu->period_us >= RAZOR_FIFO_BATCH_US) {
        return 0;
    }
    const uint64_t due = imu_oldest_stamp(imu, clock) + (RAZOR_FIFO_BATCH_US - imu->period_us);
    return due < fallback ? due : fallback;
}

static void imu_decode(struct imu *imu, const struct clock *clock, const uint8_t b[IMU_SAMPLE_BYTES],
                       struct imu_batch *out)
{
    struct sample *s = &out->sample[out->count++];
    sample_set_time(s, clock_at(clock, imu->unread_time[0]));
    for (int i = 0; i < 3; i++) {
        s->accel[i] = be16(&b[2 * i]);
        s->gyro[i] = be16(&b[8 + 2 * i]);
        s->mag[i] = 0;
    }
    s->temp = be16(&b[6]);
    s->flags = 0;
    s->scale = SAMPLE_SCALE(imu->applied.gyro_fs, imu->applied.accel_fs, 0);
    imu->unread--;
    for (uint16_t i = 0; i < imu->unread; i++) {
        imu->unread_time[i] = imu->unread_time[i + 1];
    }
    imu->n.samples++;
}

/* Match `fresh` new samples to the stamps: k0 and k1 were the edge counts before and after the
 * count's transfer, so fresh is between k0 - matched and k1 - matched; fewer means stamps whose
 * samples the FIFO never took (just after a reset: lost), more means edges not seen. */
static void imu_match(struct imu *imu, uint16_t fresh, uint32_t k0, uint32_t k1)
{
    uint32_t available = k1 - imu->matched;
    const uint32_t before = k0 - imu->matched;
    if (fresh < before) {
        const uint32_t skip = before - fresh; /* the oldest stamps have no sample in the FIFO */
        if (!imu->after_reconfigure) {
            imu->lost_pending += skip;
            imu->n.lost += skip;
        }
        imu->matched += skip;
        available -= skip;
    }
    if (available > IMU_STAMPS) { /* stamps overwritten before they were matched: edges too late */
        imu->matched += available - IMU_STAMPS;
        available = IMU_STAMPS;
    }
    const uint32_t stamped = fresh < available ? fresh : available;
    const uint32_t unstamped = fresh - stamped;
    const uint16_t first = imu->unread;
    const uint32_t period = imu->period_us;
    /* unstamped ones are the oldest: their edges were not seen */
    for (uint32_t i = 0; i < fresh; i++) {
        uint32_t t;
        if (i >= unstamped) {
            t = imu->stamp[(imu->matched + (i - unstamped)) % IMU_STAMPS];
        } else if (stamped) {
            t = imu->stamp[imu->matched % IMU_STAMPS] - (unstamped - i) * period;
        } else {
            t = (uint32_t)imu->last_time + (i + 1u) * period;
        }
        imu->unread_time[first + i] = t;
    }
    imu->n.unstamped += unstamped;
    imu->matched += stamped;
    imu->after_reconfigure = false;
    imu->unread = (uint16_t)(first + fresh);
}

/* The count came: match its new samples to the stamps, and say how many the burst takes (at most
 * RAZOR_IMU_READS_PER_POLL; the rest after the next count). */
/* The edges a count can have seen: those up to its transfer's end, IMU_COUNT_SEEN_US at most after
 * it started (not those up to the pass that noticed its end, which a USB wait may have held up). */
static uint32_t imu_edges_by(const struct imu *imu, const struct clock *clock, uint32_t k0, uint64_t until)
{
    const uint32_t last = imu->stamps;
    /* the ring keeps the newest IMU_STAMPS: edges before them came before the count's end */
    uint32_t k = last - k0 > IMU_STAMPS ? last - IMU_STAMPS : k0;
    while (k != last && clock_at(clock, imu->stamp[k % IMU_STAMPS]) <= until) {
        k++;
    }
    return k;
}

static void imu_count_done(struct imu *imu, const struct clock *clock)
{
    const uint32_t k1 = imu_edges_by(imu, clock, imu->k0, imu->count_at + IMU_COUNT_SEEN_US);
    imu->last_count_at = imu->count_at;
    const uint16_t count = (uint16_t)(((imu->rx[0] & 0x1Fu) << 8) | imu->rx[1]);
    const uint16_t n = count / IMU_SAMPLE_BYTES;
    if (count % IMU_SAMPLE_BYTES != 0 || n >= IMU_FIFO_SAMPLES || n < imu->unread) {
        /* full (samples were refused), or out of step after a broken read */
        imu_out_of_step(imu);
        return;
    }
    if (n > imu->unread) {
        imu_match(imu, (uint16_t)(n - imu->unread), imu->k0, k1);
    }
    imu->take = imu->unread < RAZOR_IMU_READS_PER_POLL ? imu->unread : RAZOR_IMU_READS_PER_POLL;
}

/* The burst came: its samples, with their times. */
static void imu_burst_done(struct imu *imu, const struct clock *clock, struct imu_batch *out)
{
    const uint16_t take = imu->take;
    imu->take = 0;
    for (uint16_t i = 0; i < take; i++) {
        imu->last_time = clock_at(clock, imu->unread_time[0]);
        imu_decode(imu, clock, &imu->rx[i * IMU_SAMPLE_BYTES], out);
    }
}

/* The transfer under way ended: its result taken where its sequence is. */
static void imu_done(struct imu *imu, struct clock *clock, uint64_t now, int result, struct imu_batch *out)
{
    const enum imu_op op = (enum imu_op)imu->i2c.op;
    const bool ok = i2c_dev_done(&imu->i2c, result);
    switch (op) {
    case IMU_OP_H_RESET: /* answered or not: the chip gets its time, then WHO_AM_I says */
        imu->unread = 0;
        imu->take = 0;
        imu->fifo_reset_pending = false;
        imu->tries = 0;
        imu_enter(imu, IMU_WAIT_RESET, now);
        return;
    case IMU_OP_WHO_AM_I:
        if (!ok) {
            if (++imu->tries >= 3) { /* one bus error is not an absence */
                imu->absence = IMU_NO_ANSWER;
                imu_enter(imu, IMU_ABSENT, now);
            }
            return;
        }
        imu->who_am_i = imu->rx[0];
        if (imu->who_am_i != MPU9250_WHO_AM_I_VALUE) {
            imu->absence = IMU_WRONG_ID;
            imu_enter(imu, IMU_ABSENT, now);
            return;
        }
        imu->absence = IMU_FOUND;
        imu->step = 0;
        imu->restore = false;
        imu_enter(imu, IMU_CONFIGURE, now);
        return;
    case IMU_OP_TABLE:
        imu_table_done(imu, ok, now);
        return;
    case IMU_OP_FIFO_RESET:
        imu_fifo_reset_done(imu, ok);
        return;
    case IMU_OP_CHECK:
        if (ok) {
            const struct imu_reg *r = &imu->regs[imu->check_next];
            imu->check_next = (uint8_t)((imu->check_next + 1u) % IMU_REG_COUNT);
            if (!imu_reg_ok(r, imu->rx[0])) {
                imu->n.register_mismatches++;
                imu->n.resets++;
                imu_enter(imu, IMU_RESET, now);
            }
        }
        return;
    case IMU_OP_COUNT:
        if (ok) { /* a count that failed took nothing from the FIFO: again */
            imu_count_done(imu, clock);
        }
        return;
    case IMU_OP_FIFO:
        if (ok) {
            imu_burst_done(imu, clock, out);
        } else {
            imu->take = 0;
            imu_out_of_step(imu); /* part of them may have been taken: the FIFO is out of step */
        }
        return;
    case IMU_OP_NONE:
        return;
    }
}

/* Running: a register read back when due, then the FIFO reset if one is pending, the burst the
 * count asked for, or the count when the FIFO is due. */
static void imu_run(struct imu *imu, struct bus *bus, struct clock *clock, uint64_t now)
{
    if (now >= imu->check_at && !imu->take) {
        imu->check_at = now + RAZOR_REGISTER_CHECK_US;
        (void)imu_read(imu, bus, now, IMU_OP_CHECK, imu->regs[imu->check_next].reg, 1);
        return;
    }
    if (imu->fifo_reset_pending) {
        imu_fifo_reset_step(imu, bus, now);
        return;
    }
    if (imu->take) {
        (void)imu_read(imu, bus, now, IMU_OP_FIFO, MPU9250_FIFO_R_W, (size_t)imu->take * IMU_SAMPLE_BYTES);
        return;
    }
    if (now >= imu_fifo_due(imu, clock)) {
        const uint32_t k0 = imu->stamps;
        if (imu_read(imu, bus, now, IMU_OP_COUNT, MPU9250_FIFO_COUNTH, 2)) {
            imu->k0 = k0;
            imu->count_at = now;
        }
    }
}

void imu_poll(struct imu *imu, struct bus *bus, struct clock *clock, struct imu_batch *out)
{
    out->count = 0;
    out->lost_before = imu->lost_pending;
    imu->lost_pending = 0;
    const uint64_t now = clock_now(clock);
    if (imu->i2c.op != IMU_OP_NONE) {
        const int result = bus_result(bus, BUS_IMU, now);
        if (result == BUS_PENDING) {
            return;
        }
        imu_done(imu, clock, now, result, out);
    }
    if (imu->i2c.failures > RAZOR_FAILURES_MAX && (imu->state == IMU_RUN || imu->state == IMU_CONFIGURE)) {
        imu->i2c.failures = 0;
        imu->n.resets++;
        imu_enter(imu, IMU_RESET, now);
    }
    switch (imu->state) {
    case IMU_RESET:
        (void)i2c_dev_write(&imu->i2c, bus, now, IMU_OP_H_RESET, MPU9250_PWR_MGMT_1, MPU9250_H_RESET);
        return;
    case IMU_WAIT_RESET:
        if (now - imu->since >= MPU9250_RESET_WAIT_US) {
            (void)imu_read(imu, bus, now, IMU_OP_WHO_AM_I, MPU9250_WHO_AM_I, 1);
        }
        return;
    case IMU_CONFIGURE:
        imu_table_step(imu, bus, now);
        return;
    case IMU_RUN:
        imu_run(imu, bus, clock, now);
        return;
    case IMU_ABSENT:
        if (now - imu->since >= RAZOR_PROBE_RETRY_US) {
            imu_enter(imu, IMU_RESET, now);
        }
        return;
    }
}

uint64_t imu_next_due(const struct imu *imu, const struct clock *clock)
{
    if (imu->i2c.op != IMU_OP_NONE) {
        return UINT64_MAX; /* the transfer's end (or its deadline, bus_next_due) */
    }
    switch (imu->state) {
    case IMU_WAIT_RESET:
        return imu->since + MPU9250_RESET_WAIT_US;
    case IMU_ABSENT:
        return imu->since + RAZOR_PROBE_RETRY_US;
    case IMU_RUN: {
        const uint64_t fifo = imu_fifo_due(imu, clock);
        return fifo < imu->check_at ? fifo : imu->check_at;
    }
    default:
        return 0; /* now */
    }
}
