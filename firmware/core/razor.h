/*
 * razor: the firmware of the SparkFun 9DoF Razor IMU M0, as one struct and a polled main loop.
 *
 * The board layer (the Arduino sketch, or the emulator) owns one struct razor, calls razor_init
 * once at boot and razor_poll from its loop; everything goes through hal.h. What the firmware does
 * (DESIGN.md, wire protocol): HEARTBEAT at 1 Hz with custom_mode = samples the stream carried
 * since boot and SYS_STATUS beside it; HIGHRES_IMU at the message interval (off at boot), its
 * time_usec the 64-bit device time; the parameter protocol over the one parameter table;
 * COMMAND_LONG / COMMAND_INT SET/GET_MESSAGE_INTERVAL, REQUEST_MESSAGE,
 * REQUEST_AUTOPILOT_CAPABILITIES, PREFLIGHT_REBOOT_SHUTDOWN, each acknowledged (any other command:
 * MAV_RESULT_UNSUPPORTED; a parameter that is NaN, infinite, fractional or out of range:
 * MAV_RESULT_DENIED, and nothing changes); AUTOPILOT_VERSION with the chip's serial number as uid;
 * TIMESYNC; a transmit ring that drops its oldest samples when the host does not read, counts
 * them and says so by STATUSTEXT; a missing sensor named by STATUSTEXT, with MAV_STATE_CRITICAL.
 * The parameters kept in a flash row (settings.h): loaded at boot when the row is whole and of
 * this table (else the defaults, said by one STATUSTEXT to the first host that talks);
 * PREFLIGHT_STORAGE 0 loads the row, 1 stores the values (written when the MPU-9250's FIFO has
 * just been read, so that its 36 samples cover the CPU's stall), 2 resets to the defaults and
 * erases the row; REQUEST_MESSAGE(STATUSTEXT) says where the values came from.
 */
#ifndef RAZOR_RAZOR_H
#define RAZOR_RAZOR_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "bus.h"
#include "clock.h"
#include "imu.h"
#include "link.h"
#include "mag.h"
#include "params.h"
#include "ring.h"
#include "settings.h"

#ifdef __cplusplus
extern "C" {
#endif

/* What the firmware keeps across a reset of the MCU: the board layer places it in RAM that its
 * start-up code leaves alone, and a power-on reset clears (RCAUSE POR, or a check that fails). */
struct razor_retained {
    uint32_t magic;        /* RAZOR_RETAINED_MAGIC once set up */
    uint32_t resets[4];    /* since power-on: watchdog, brown-out, reset pin, software (hal_reboot) */
    uint32_t check;        /* over the above */
    uint64_t time;         /* the 64-bit clock as the main loop last saw it ... */
    uint32_t time32;       /* ... and the micros() reading it came from */
    volatile uint32_t stamp32; /* micros() at the latest data-ready interrupt */
};

enum razor_reset_kind { RAZOR_RESET_WATCHDOG, RAZOR_RESET_BROWNOUT, RAZOR_RESET_PIN, RAZOR_RESET_SOFTWARE };

struct razor_boot {
    const float *params; /* RAZOR_PARAM_COUNT starting values (a build's own defaults), or NULL */
    bool stream_on_boot; /* for ground stations that never ask for the stream */
    struct razor_retained *retained; /* kept across resets by the board layer, or NULL */
};

struct razor_stats {
    uint32_t samples_sent;     /* HIGHRES_IMU frames packed into the USB queue */
    uint32_t dropped_overflow; /* dropped from the ring: the host did not read */
    uint32_t skipped_sensor;   /* stream samples lost to sensor read errors and FIFO overflows */
    uint32_t param_rejects;
    uint32_t commands;
    uint32_t commands_refused; /* MAV_RESULT_DENIED */
    uint32_t heartbeats;
};

struct razor {
    struct clock clock;
    struct params params;
    struct bus bus; /* the I2C bus the two chips share */
    struct imu imu;
    struct mag mag;
    struct link link;
    struct ring ring;
    uint8_t serial[16];
    /* the stream */
    int32_t interval_us; /* -1: off, 0: every sample, > 0: the interval asked for */
    uint32_t every;      /* one sample slot in `every` is sent */
    uint32_t slot;       /* sample slots since the interval was set, modulo every */
    uint32_t emitted;    /* slots the stream selected since boot: HEARTBEAT custom_mode */
    int16_t mag_counts[3];
    bool mag_valid;
    bool mag_fresh;
    /* what is due */
    uint64_t next_heartbeat;
    uint64_t last_drop_report;
    uint32_t unreported_drops;
    uint64_t next_missing_report;
    uint32_t imu_resets_seen;
    uint32_t bus_recoveries_seen;
    int16_t param_next; /* the next PARAM_VALUE of a PARAM_REQUEST_LIST; -1: none */
    bool reboot_pending;
    uint64_t reboot_by;
    /* load: time in passes that did something, over each heartbeat's second */
    uint64_t busy_us;
    uint64_t busy_since;
    uint16_t load_permille; /* SYS_STATUS.load */
    uint32_t pass_us_max;   /* the longest pass of the main loop since boot */
    struct razor_stats n;
    /* resets and the watchdog */
    struct razor_retained *kept; /* NULL: the board keeps nothing across resets */
    uint8_t reset_cause;         /* hal_reset_cause() at boot */
    uint64_t uptime_before;      /* the device time the run before this boot ended at (0: unknown) */
    uint64_t watchdog_fed;       /* when the watchdog was last fed */
    uint32_t watchdog_feeds;
    bool sensor_outage;          /* the IMU driver went back through reset: its gap is to be counted */
    uint64_t last_sample_time;   /* the newest sample's time */
    /* the settings kept in flash */
    struct params defaults; /* what the board boots on without a row, and resets to */
    struct settings settings;
};

void razor_init(struct razor *r, const struct razor_boot *boot);
void razor_poll(struct razor *r);

/* The MPU-9250's data-ready interrupt (its INT line): the board layer's handler calls this at each
 * edge. It only records micros() for the driver, and may preempt razor_poll anywhere. */
void razor_data_ready(struct razor *r);

/* When the firmware next has something to do by the clock: its drivers' waits and reads, the
 * heartbeat, reports, a transfer's deadline (UINT64_MAX: nothing until data arrives). A board may
 * sleep until then or until an interrupt (a transfer's end is one); the emulator runs the loop at
 * these moments, at a transfer's end and when data arrives. */
uint64_t razor_next_due(const struct razor *r);

/* Samples not yet wholly in the USB bank: in the transmit ring, or packed in the USB queue. */
static inline uint16_t razor_pending(const struct razor *r)
{
    return (uint16_t)(r->ring.count + r->link.tx_samples);
}

/* Bytes in the USB queue, not yet in the endpoint's bank. */
static inline uint16_t razor_usb_queued(const struct razor *r)
{
    return r->link.tx_len;
}

static inline bool razor_streaming(const struct razor *r)
{
    return r->interval_us >= 0;
}

/* Every counter of every module as one array (names by razor_counter_name), for the board
 * layer's own reporting and the emulator's statistics. Returns how many were written. */
size_t razor_counters(const struct razor *r, uint32_t *out, size_t cap);
const char *razor_counter_name(size_t index);

#ifdef __cplusplus
}
#endif

#endif /* RAZOR_RAZOR_H */
