/*
 * imu: the MPU-9250 accelerometer and gyro, over I2C, read through its FIFO.
 *
 * A small state machine (STYLE 15): reset, wait for the reset, check WHO_AM_I, configure from a
 * register table ({register, bits to set, bits to clear}), then run. While running, one register
 * of the table is read back every 100 ms; a mismatch (the chip was reset by a brown-out) or more
 * than RAZOR_FAILURES_MAX failed transfers in a row sends the driver back through reset.
 *
 * The FIFO lets a loop held up by USB skip no sample. It is read as PX4's InvenSense drivers read
 * it: FIFO_COUNTH/L alone, then exactly the whole samples counted, in one burst. Each sample is
 * timed by the data-ready stamp (imu_data_ready) matched to it, or one period after the one before
 * when it has none (counted). What a FIFO reset throws away is counted from the stamps. The whole
 * of it: docs/firmware.md, "The sensor drivers".
 */
#ifndef RAZOR_IMU_H
#define RAZOR_IMU_H

#include <stdbool.h>
#include <stdint.h>

#include "bus.h"
#include "clock.h"
#include "i2c_dev.h"
#include "razor_config.h"
#include "sample.h"

#define IMU_SAMPLE_BYTES 14 /* ACCEL_XOUT_H .. GYRO_ZOUT_L: accel, temperature, gyro */
#define IMU_REG_COUNT 11
#define IMU_FIFO_SAMPLES 36 /* whole samples the 512-byte FIFO holds */
#define IMU_STAMPS 64       /* data-ready stamps kept (a power of two, more than the FIFO holds) */
#define IMU_COUNT_SEEN_US 150u /* a FIFO count's transfer ends by then (120 us at 400 kHz, and the
                                  INT handler's latency) */

enum imu_state {
    IMU_RESET,      /* send H_RESET */
    IMU_WAIT_RESET, /* give the chip its 100 ms, then check WHO_AM_I */
    IMU_CONFIGURE,  /* write the register table, read it back, reset the FIFO */
    IMU_RUN,        /* read the FIFO; read one register back every 100 ms */
    IMU_ABSENT,     /* no answer or the wrong WHO_AM_I: look again every second */
};

/* What the transfer under way is for. */
enum imu_op {
    IMU_OP_NONE,
    IMU_OP_H_RESET,    /* PWR_MGMT_1 H_RESET */
    IMU_OP_WHO_AM_I,
    IMU_OP_TABLE,      /* the register table: write step, then read it back (step - IMU_REG_COUNT) */
    IMU_OP_FIFO_RESET, /* the FIFO reset's writes, step 0..3 */
    IMU_OP_CHECK,      /* one register read back */
    IMU_OP_COUNT,      /* FIFO_COUNTH/L */
    IMU_OP_FIFO,       /* the burst from FIFO_R_W */
};

enum imu_absence {
    IMU_FOUND = 0,
    IMU_NO_ANSWER,
    IMU_WRONG_ID,
};

/* What the parameters ask of the chip. */
struct imu_settings {
    uint16_t odr_hz;    /* 1 kHz / (1 + SMPLRT_DIV) */
    uint8_t gyro_fs;    /* GYRO_FS_SEL */
    uint8_t accel_fs;   /* ACCEL_FS_SEL */
    uint8_t dlpf_cfg;   /* CONFIG DLPF_CFG, 1..6 */
    uint8_t a_dlpf_cfg; /* ACCEL_CONFIG2 A_DLPFCFG */
};

struct imu_reg {
    uint8_t reg;
    uint8_t set;   /* bits that must read 1 */
    uint8_t clear; /* bits that must read 0 */
};

struct imu_counters {
    uint32_t samples;             /* read from the FIFO */
    uint32_t lost;                /* sample slots lost to FIFO overflows and failed reads */
    uint32_t resets;              /* times the driver went back through reset */
    uint32_t fifo_resets;         /* after an overflow or a failed read */
    uint32_t register_mismatches; /* a register read back was not what was written */
    uint32_t unstamped;           /* samples without a data-ready stamp: timed by the period */
};

struct imu {
    enum imu_state state;
    uint64_t since; /* when the state was entered */
    enum imu_absence absence;
    uint8_t who_am_i;
    struct imu_settings want;    /* from the parameters */
    struct imu_settings applied; /* what the samples in the FIFO were taken with */
    struct imu_settings built;   /* what the register table being written holds */
    uint32_t period_us;
    struct imu_reg regs[IMU_REG_COUNT];
    uint8_t check_next;
    uint64_t check_at;
    /* the bus's side: one transfer at a time (i2c.op an enum imu_op), its result taken at a later
     * pass; i2c.transfers and i2c.errors count them */
    struct i2c_dev i2c;
    uint8_t step;     /* where the table or the FIFO reset is */
    uint8_t tries;    /* WHO_AM_I reads so far */
    bool restore;     /* configured again after a stuck bus: what the FIFO reset throws away is lost */
    uint64_t count_at; /* when the count's transfer started */
    uint32_t k0;      /* edges when the count's transfer started */
    uint32_t fifo_on_at; /* edges when the FIFO's writes were enabled again */
    uint16_t take;    /* samples the burst under way reads (0: none wanted) */
    uint8_t rx[RAZOR_IMU_READS_PER_POLL * IMU_SAMPLE_BYTES];
    /* the data-ready interrupt's side (imu_data_ready): written there, read here */
    volatile uint32_t stamp[IMU_STAMPS]; /* micros() at the latest edges */
    volatile uint32_t stamps;            /* edges since boot, modulo 2^32 */
    /* the FIFO's side */
    uint32_t matched;        /* edges matched to samples counted in the FIFO (or given up) */
    bool fifo_reset_pending; /* a reset to do (or to finish: a write of it failed) */
    bool reset_counts_lost;  /* what that reset throws away is lost (not a new configuration) */
    bool after_reconfigure;  /* the FIFO restarted with a new configuration */
    uint16_t unread;         /* samples counted in the FIFO, not read yet */
    uint32_t unread_time[IMU_FIFO_SAMPLES]; /* their times (micros), oldest first */
    uint64_t last_time;      /* time of the newest sample counted */
    uint64_t last_count_at;  /* when the count was last read */
    uint32_t lost_pending;   /* lost sample slots not yet reported */
    struct imu_counters n;
};

/* What one pass read: samples with time, counts and scale; flags and mag left to the caller. */
struct imu_batch {
    struct sample sample[RAZOR_IMU_READS_PER_POLL];
    uint8_t count;
    uint32_t lost_before; /* sample slots lost before the first of these */
};

void imu_init(struct imu *imu, const struct imu_settings *want, uint64_t now);

/* New settings from the parameters; applied at once (reconfigure, FIFO reset). */
void imu_configure(struct imu *imu, const struct imu_settings *want);

/* One pass: take the result of the transfer under way, advance the state machine, start the next
 * transfer it needs (the samples of a burst that ended are in out). */
void imu_poll(struct imu *imu, struct bus *bus, struct clock *clock, struct imu_batch *out);

/* The bus was stuck and is free again: configure the chip again (what it lost is counted). */
void imu_restore(struct imu *imu, uint64_t now);

/* The data-ready interrupt: the time of the edge (micros()). Called from the board's handler. */
static inline void imu_data_ready(struct imu *imu, uint32_t now32)
{
    const uint32_t k = imu->stamps;
    imu->stamp[k % IMU_STAMPS] = now32;
    imu->stamps = k + 1u;
}

/* When the driver next has something to do by the clock (a transfer under way: the bus says). */
uint64_t imu_next_due(const struct imu *imu, const struct clock *clock);

static inline bool imu_running(const struct imu *imu)
{
    return imu->state == IMU_RUN;
}

#endif /* RAZOR_IMU_H */
