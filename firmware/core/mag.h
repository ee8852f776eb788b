/*
 * mag: the AK8963 magnetometer inside the MPU-9250 package, reached through the MPU-9250's I2C
 * bypass (INT_PIN_CFG BYPASS_EN), so it answers only while the imu driver runs.
 *
 * A state machine as imu's: probe WIA, soft reset, read the fuse ROM's sensitivity adjustment
 * (ASA), power down, start continuous measurement (8 or 100 Hz, 14 or 16 bit), run. ST1 is read
 * when a measurement is due; DRDY then the data and ST2 (which ends the read). ST2 HOFL (the sum
 * of the three axes' magnitudes reached 4912 uT) makes the reading invalid: it is counted and not
 * passed on as fresh. DOR (a measurement was overwritten before it was read) is counted.
 * Every mode change goes through power-down with the 100 us wait the datasheet asks for.
 */
#ifndef RAZOR_MAG_H
#define RAZOR_MAG_H

#include <stdbool.h>
#include <stdint.h>

#include "bus.h"
#include "i2c_dev.h"
#include "imu.h"

enum mag_state {
    MAG_PROBE,           /* read WIA, then soft reset */
    MAG_RESET_WAIT,      /* then fuse ROM access */
    MAG_FUSE_WAIT,       /* then read ASA, power down */
    MAG_POWER_DOWN_WAIT, /* then the measurement mode */
    MAG_RUN,
    MAG_ABSENT,          /* look again every second */
};

/* What the transfer under way is for. */
enum mag_op {
    MAG_OP_NONE,
    MAG_OP_WIA,
    MAG_OP_SRST,       /* CNTL2 soft reset */
    MAG_OP_FUSE,       /* CNTL1 fuse ROM access */
    MAG_OP_ASA,        /* the three sensitivity adjustments */
    MAG_OP_FUSE_OFF,   /* CNTL1 power-down after the fuse ROM */
    MAG_OP_MODE,       /* CNTL1 the measurement mode */
    MAG_OP_MODE_BACK,  /* CNTL1 read back */
    MAG_OP_POWER_DOWN, /* CNTL1 power-down before another mode */
    MAG_OP_CHECK,      /* CNTL1 read back while running */
    MAG_OP_ST1,
    MAG_OP_DATA,       /* HXL .. HZH, ST2 */
    MAG_OP_STALE,      /* begun before a restart: its result is thrown away */
};

struct mag_settings {
    uint8_t mode; /* CNTL1 MODE: continuous 8 Hz (0x02) or 100 Hz (0x06) */
    bool bit16;   /* CNTL1 BIT: 16-bit output */
};

struct mag_counters {
    uint32_t samples;             /* readings taken */
    uint32_t overflows;           /* ST2 HOFL: readings refused */
    uint32_t overruns;            /* ST1 DOR: readings the chip overwrote unread */
    uint32_t resets;
    uint32_t register_mismatches;
};

struct mag {
    enum mag_state state;
    struct i2c_dev i2c; /* the transfer under way (i2c.op an enum mag_op) and the transfers counted */
    uint64_t since;
    enum imu_absence absence;
    uint8_t wia;
    struct mag_settings want;
    struct mag_settings applied;
    uint8_t asa[3];     /* fuse ROM sensitivity adjustment, per axis */
    float scale[2][3];  /* gauss per raw count at 14 and 16 bit, the adjustment in, per axis */
    int16_t counts[3];  /* the latest reading, AK8963 axes, raw */
    uint32_t period_us;
    uint64_t expected;  /* when the next measurement should be ready */
    uint64_t last_look; /* when ST1 was last read */
    uint64_t check_at;
    uint8_t tries;    /* WIA reads so far */
    uint8_t step;     /* within a state: PROBE WIA then SRST, FUSE_WAIT ASA then power-down,
                         POWER_DOWN_WAIT the mode then its read-back */
    uint8_t st1;      /* ST1 of the measurement being read */
    uint8_t rx[7];
    struct mag_counters n;
};

void mag_init(struct mag *mag, const struct mag_settings *want, uint64_t now);
void mag_configure(struct mag *mag, const struct mag_settings *want);
/* The bus was reset under the magnetometer (the MPU-9250 went through reset): start over. */
void mag_restart(struct mag *mag, uint64_t now);
/* One pass: the result of the transfer under way taken, then (when start: the AK8963 is reachable,
 * the MPU-9250 configured for its bypass) the next started; true when a new valid reading is in
 * mag->counts. */
bool mag_poll(struct mag *mag, struct bus *bus, uint64_t now, bool start);

/* When the driver next has something to do by the clock. */
uint64_t mag_next_due(const struct mag *mag);

static inline bool mag_running(const struct mag *mag)
{
    return mag->state == MAG_RUN;
}

/* The AK8963 sensitivity adjustment (datasheet 8.3.11): H_adj = H * ((ASA - 128) * 0.5 / 128 + 1). */
static inline double mag_adjustment(uint8_t asa)
{
    return ((double)asa - 128.0) * 0.5 / 128.0 + 1.0;
}

#endif /* RAZOR_MAG_H */
