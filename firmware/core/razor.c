#include "razor.h"

#include <math.h>
#include <string.h>

#include "hal.h"
#include "mpu9250_regs.h"
#include "razor_tables.h"
#include "text.h"
#include "version.h"

#define SENSORS (MAV_SYS_STATUS_SENSOR_3D_GYRO | MAV_SYS_STATUS_SENSOR_3D_ACCEL | MAV_SYS_STATUS_SENSOR_3D_MAG)
#define FLOAT_INT32_MAX 2147483520.0f /* the largest float below 2^31 */
#define MSGID_MAX 16777215.0f         /* MAVLink 2 message ids have 24 bits */

/* ---- control messages ------------------------------------------------------------------- */

/* Pack into a copy of the sequence state; the queue takes the frame and the state, or neither. */
#define CTRL_BEGIN(r) \
    mavlink_message_t msg_; \
    mavlink_status_t st_ = (r)->link.tx_status
#define CTRL_END(r, len) link_ctrl_commit(&(r)->link, &msg_, &st_, (len))

static bool send_text(struct razor *r, uint8_t severity, const struct text *t)
{
    CTRL_BEGIN(r);
    mavlink_msg_statustext_pack_status(RAZOR_SYSTEM_ID, RAZOR_COMPONENT_ID, &st_, &msg_, severity,
                                       t->buf, 0, 0);
    return CTRL_END(r, MAVLINK_MSG_ID_STATUSTEXT_LEN);
}

static bool send_param(struct razor *r, int index)
{
    char id[RAZOR_PARAM_ID_MAX] = {0};
    const char *name = RAZOR_PARAM_DEFS[index].name;
    for (int i = 0; i < RAZOR_PARAM_ID_MAX && name[i]; i++) {
        id[i] = name[i];
    }
    CTRL_BEGIN(r);
    mavlink_msg_param_value_pack_status(RAZOR_SYSTEM_ID, RAZOR_COMPONENT_ID, &st_, &msg_, id,
                                        r->params.value[index], RAZOR_PARAM_DEFS[index].type,
                                        RAZOR_PARAM_COUNT, (uint16_t)index);
    return CTRL_END(r, MAVLINK_MSG_ID_PARAM_VALUE_LEN);
}

static uint8_t system_status(const struct razor *r)
{
    if (r->imu.absence != IMU_FOUND || (imu_running(&r->imu) && r->mag.absence != IMU_FOUND)) {
        return MAV_STATE_CRITICAL;
    }
    if (!imu_running(&r->imu)) {
        return MAV_STATE_BOOT;
    }
    return razor_streaming(r) ? MAV_STATE_ACTIVE : MAV_STATE_STANDBY;
}

static bool send_heartbeat(struct razor *r)
{
    CTRL_BEGIN(r);
    mavlink_msg_heartbeat_pack_status(RAZOR_SYSTEM_ID, RAZOR_COMPONENT_ID, &st_, &msg_,
                                      MAV_TYPE_GENERIC, MAV_AUTOPILOT_GENERIC, 0, r->emitted,
                                      system_status(r));
    return CTRL_END(r, MAVLINK_MSG_ID_HEARTBEAT_LEN);
}

static bool send_sys_status(struct razor *r)
{
    uint32_t health = 0;
    if (imu_running(&r->imu)) {
        health |= MAV_SYS_STATUS_SENSOR_3D_GYRO | MAV_SYS_STATUS_SENSOR_3D_ACCEL;
    }
    if (mag_running(&r->mag)) {
        health |= MAV_SYS_STATUS_SENSOR_3D_MAG;
    }
    /* errors_count1..4: samples dropped from the ring, stream samples skipped by the sensor, I2C
     * errors, driver resets (each modulo 2^16, for a host that unwraps them) */
    CTRL_BEGIN(r);
    mavlink_msg_sys_status_pack_status(
        RAZOR_SYSTEM_ID, RAZOR_COMPONENT_ID, &st_, &msg_, SENSORS, SENSORS, health, r->load_permille, UINT16_MAX, -1,
        -1, 0, (uint16_t)r->link.n.rx_errors, (uint16_t)r->n.dropped_overflow,
        (uint16_t)r->n.skipped_sensor, (uint16_t)(r->imu.i2c.errors + r->mag.i2c.errors),
        (uint16_t)(r->imu.n.resets + r->mag.n.resets), 0, 0, 0);
    return CTRL_END(r, MAVLINK_MSG_ID_SYS_STATUS_LEN);
}

static bool send_autopilot_version(struct razor *r)
{
    const uint64_t caps = MAV_PROTOCOL_CAPABILITY_MAVLINK2 | MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST |
                          MAV_PROTOCOL_CAPABILITY_COMMAND_INT;
    const uint32_t version = ((uint32_t)RAZOR_VERSION_MAJOR << 24) | ((uint32_t)RAZOR_VERSION_MINOR << 16) |
                             ((uint32_t)RAZOR_VERSION_PATCH << 8) | FIRMWARE_VERSION_TYPE_OFFICIAL;
    uint8_t name[8] = {0};
    memcpy(name, RAZOR_FIRMWARE_NAME, sizeof RAZOR_FIRMWARE_NAME < 8 ? sizeof RAZOR_FIRMWARE_NAME : 8);
    const uint8_t zeros[8] = {0};
    uint8_t uid2[18] = {0};
    memcpy(uid2, r->serial, 16);
    uint64_t uid = 0;
    for (int i = 7; i >= 0; i--) {
        uid = (uid << 8) | r->serial[i];
    }
    CTRL_BEGIN(r);
    mavlink_msg_autopilot_version_pack_status(RAZOR_SYSTEM_ID, RAZOR_COMPONENT_ID, &st_, &msg_, caps,
                                              version, 0, 0, 0, name, zeros, zeros, RAZOR_USB_VID,
                                              RAZOR_USB_PID, uid, uid2);
    return CTRL_END(r, MAVLINK_MSG_ID_AUTOPILOT_VERSION_LEN);
}

static int32_t stream_interval(const struct razor *r)
{
    return r->interval_us < 0 ? -1 : (int32_t)(r->every * r->imu.period_us);
}

static bool send_message_interval(struct razor *r, uint16_t msgid)
{
    int32_t interval = 0; /* 0: not available */
    if (msgid == MAVLINK_MSG_ID_HIGHRES_IMU) {
        interval = stream_interval(r);
    } else if (msgid == MAVLINK_MSG_ID_HEARTBEAT || msgid == MAVLINK_MSG_ID_SYS_STATUS) {
        interval = (int32_t)RAZOR_HEARTBEAT_US;
    }
    CTRL_BEGIN(r);
    mavlink_msg_message_interval_pack_status(RAZOR_SYSTEM_ID, RAZOR_COMPONENT_ID, &st_, &msg_, msgid, interval);
    return CTRL_END(r, MAVLINK_MSG_ID_MESSAGE_INTERVAL_LEN);
}

static bool send_ack(struct razor *r, uint16_t command, uint8_t result, uint8_t sys, uint8_t comp)
{
    CTRL_BEGIN(r);
    mavlink_msg_command_ack_pack_status(RAZOR_SYSTEM_ID, RAZOR_COMPONENT_ID, &st_, &msg_, command, result,
                                        0, 0, sys, comp);
    return CTRL_END(r, MAVLINK_MSG_ID_COMMAND_ACK_LEN);
}

/* ---- parameters ------------------------------------------------------------------------- */

static struct imu_settings imu_settings_of(const struct params *p)
{
    struct imu_settings s = {0};
    s.odr_hz = (uint16_t)params_get(p, RAZOR_P_IMU_ODR_HZ);
    for (uint8_t i = 0; i < RAZOR_FS_COUNT; i++) {
        if ((float)RAZOR_GYRO_FSR_DPS[i] == params_get(p, RAZOR_P_IMU_GYRO_FSR)) {
            s.gyro_fs = i;
        }
        if ((float)RAZOR_ACCEL_FSR_G[i] == params_get(p, RAZOR_P_IMU_ACCEL_FSR)) {
            s.accel_fs = i;
        }
    }
    for (int i = 0; i < RAZOR_DLPF_CHOICES; i++) {
        if ((float)RAZOR_DLPF_CONFIG[i].hz == params_get(p, RAZOR_P_IMU_DLPF_HZ)) {
            s.dlpf_cfg = RAZOR_DLPF_CONFIG[i].dlpf_cfg;
            s.a_dlpf_cfg = RAZOR_DLPF_CONFIG[i].a_dlpf_cfg;
        }
    }
    return s;
}

static struct mag_settings mag_settings_of(const struct params *p)
{
    struct mag_settings s;
    s.mode = params_get(p, RAZOR_P_MAG_ODR_HZ) == 8.0f ? AK8963_MODE_CONTINUOUS_8HZ : AK8963_MODE_CONTINUOUS_100HZ;
    s.bit16 = params_get(p, RAZOR_P_MAG_BITS) == 16.0f;
    return s;
}

static void stream_rate(struct razor *r)
{
    const uint32_t period = 1000000u / (uint32_t)params_get(&r->params, RAZOR_P_IMU_ODR_HZ);
    uint32_t every = 1;
    if (r->interval_us > 0) {
        every = ((uint32_t)r->interval_us + period / 2u) / period;
        every = every ? every : 1u;
    }
    r->every = every;
    r->slot %= every;
}

static void count_drops(struct razor *r, uint32_t dropped)
{
    r->n.dropped_overflow += dropped;
    r->unreported_drops += dropped;
}

/* A parameter changed: take it into use at once. */
static void apply_param(struct razor *r, int index)
{
    switch (index) {
    case RAZOR_P_IMU_TX_BUF:
        count_drops(r, ring_resize(&r->ring, (uint16_t)params_get(&r->params, RAZOR_P_IMU_TX_BUF)));
        return;
    case RAZOR_P_MAG_ODR_HZ:
    case RAZOR_P_MAG_BITS: {
        const struct mag_settings m = mag_settings_of(&r->params);
        mag_configure(&r->mag, &m);
        return;
    }
    default: {
        const struct imu_settings s = imu_settings_of(&r->params);
        if (memcmp(&s, &r->imu.want, sizeof s) != 0) {
            imu_configure(&r->imu, &s);
        }
        stream_rate(r);
        return;
    }
    }
}

static void refuse_param(struct razor *r, int index, const char *param_id, float value)
{
    struct text t;
    text_init(&t);
    r->n.param_rejects++;
    if (index < 0) {
        text_str(&t, "unknown parameter ");
        text_field(&t, param_id, RAZOR_PARAM_ID_MAX);
        send_text(r, MAV_SEVERITY_WARNING, &t);
        return;
    }
    text_str(&t, RAZOR_PARAM_DEFS[index].name);
    text_str(&t, " = ");
    text_float(&t, value);
    text_str(&t, " is not allowed: ");
    text_str(&t, RAZOR_PARAM_DEFS[index].allowed);
    send_text(r, MAV_SEVERITY_WARNING, &t);
    send_param(r, index); /* the unchanged value tells the sender */
}

static bool for_me(uint8_t system, uint8_t component)
{
    return (system == 0 || system == RAZOR_SYSTEM_ID) && (component == 0 || component == RAZOR_COMPONENT_ID);
}

static void on_param_set(struct razor *r, const mavlink_message_t *m)
{
    mavlink_param_set_t p;
    mavlink_msg_param_set_decode(m, &p);
    if (!for_me(p.target_system, p.target_component)) {
        return;
    }
    const int index = params_find(p.param_id);
    if (index < 0 || !params_valid(index, p.param_value)) {
        refuse_param(r, index, p.param_id, p.param_value);
        return;
    }
    r->params.value[index] = p.param_value;
    r->settings.set_by_host = true;
    apply_param(r, index);
    send_param(r, index);
}

static void on_param_request_read(struct razor *r, const mavlink_message_t *m)
{
    mavlink_param_request_read_t p;
    mavlink_msg_param_request_read_decode(m, &p);
    if (!for_me(p.target_system, p.target_component)) {
        return;
    }
    if (p.param_index >= 0) {
        if (p.param_index < RAZOR_PARAM_COUNT) {
            send_param(r, p.param_index);
        }
        return;
    }
    if (p.param_index == -1) {
        const int index = params_find(p.param_id);
        if (index >= 0) {
            send_param(r, index);
        } else {
            struct text t;
            text_init(&t);
            text_str(&t, "unknown parameter ");
            text_field(&t, p.param_id, RAZOR_PARAM_ID_MAX);
            send_text(r, MAV_SEVERITY_WARNING, &t);
        }
    }
}

/* ---- the settings in flash (settings.h) --------------------------------------------------- */

/* Where the values came from, as STATUSTEXT: a warning when a row was there and not loaded. */
static bool send_settings_text(struct razor *r)
{
    const enum settings_origin o = r->settings.origin;
    struct text t;
    settings_text(&r->settings, &t);
    return send_text(r, o == SETTINGS_CORRUPT || o == SETTINGS_OTHER_TABLE ? MAV_SEVERITY_WARNING : MAV_SEVERITY_NOTICE,
                     &t);
}

/* Take other values into use: each one that changed applied and announced (so that a host's copy
 * of them stays right). */
static void settings_apply(struct razor *r, const struct params *p)
{
    for (int i = 0; i < RAZOR_PARAM_COUNT; i++) {
        if (memcmp(&r->params.value[i], &p->value[i], sizeof p->value[i]) != 0) {
            r->params.value[i] = p->value[i];
            apply_param(r, i);
            send_param(r, i);
        }
    }
}

/* At boot: the row's values when it is whole and of this table, else the defaults, to be said. */
static void settings_boot(struct razor *r)
{
    uint8_t row[HAL_NVM_ROW_BYTES];
    struct params stored;
    hal_nvm_read(row);
    r->settings.origin = settings_decode(row, &stored, &r->settings.stores);
    if (r->settings.origin == SETTINGS_FLASH) {
        r->params = stored;
    }
    r->settings.text_due = r->settings.origin != SETTINGS_FLASH;
}

/* The write a PREFLIGHT_STORAGE left waiting, done, read back and acknowledged. */
static void settings_write(struct razor *r)
{
    const bool store = r->settings.op == SETTINGS_OP_STORE;
    const uint32_t stores = r->settings.stores + 1u;
    uint8_t row[HAL_NVM_ROW_BYTES];
    if (store) {
        settings_encode(row, &r->params, stores);
    } else {
        memset(row, 0xFF, sizeof row); /* erased */
    }
    if (imu_running(&r->imu)) {
        /* a sample the chip wrote during the last read has its stamp, and the stall's next ones
         * will have none: the driver takes unstamped samples for the oldest, so that stamp is
         * let go and the sample timed with the stall's (settings_hold_imu) */
        r->imu.matched = r->imu.stamps;
    }
    const int written = hal_nvm_write(row); /* the CPU stalls: 6 ms, and 2.5 ms a page, at most */
    r->settings.n.writes++;
    if (imu_running(&r->imu)) {
        r->settings.imu_hold = true;
        r->settings.hold_seen = r->imu.stamps;
        r->settings.hold_until = hal_micros() + 4u * r->imu.period_us;
    }
    hal_nvm_read(row);
    struct params back;
    uint32_t back_stores = 0;
    const bool ok = written == HAL_NVM_OK &&
                    (store ? settings_decode(row, &back, &back_stores) == SETTINGS_FLASH && back_stores == stores &&
                                 memcmp(&back, &r->params, sizeof back) == 0
                           : settings_erased(row));
    if (ok && store) {
        r->settings.origin = SETTINGS_FLASH;
        r->settings.set_by_host = false;
        r->settings.stores = stores;
    }
    if (!ok) {
        r->settings.n.write_failures++;
        struct text t;
        text_init(&t);
        text_str(&t, RAZOR_SETTINGS_NOT_STORED);
        send_text(r, MAV_SEVERITY_ERROR, &t);
    }
    send_ack(r, MAV_CMD_PREFLIGHT_STORAGE, ok ? MAV_RESULT_ACCEPTED : MAV_RESULT_FAILED, r->settings.op_system,
             r->settings.op_component);
    r->settings.op = SETTINGS_OP_NONE;
}

/* Whether a write's stall costs no sample now: the sensor is not running, or its FIFO has just
 * been read (what it counted read: the 36 samples it holds are far more than come during the
 * stall) and the magnetometer's last measurement has been read, its next not expected yet (at
 * most that one comes in the stall, 10 ms after the last at 100 Hz, and is read right after it,
 * before another overwrites it). */
static bool settings_stall_is_free(const struct razor *r, uint32_t samples_before, uint64_t now)
{
    if (!imu_running(&r->imu)) {
        return true;
    }
    const bool fifo_read = r->imu.n.samples != samples_before && r->imu.unread == 0;
    /* and no transfer under way: the stall holds the SERCOM's interrupt, and its deadline runs */
    return fifo_read && r->bus.user == BUS_NOBODY && (!mag_running(&r->mag) || r->mag.expected > now);
}

/* Once a pass, after the sensor's turn: the boot's text to the first host that has talked (a
 * text sent before would be lost on a port nobody reads), and a waiting write when its stall is
 * free. */
static void settings_poll(struct razor *r, uint32_t samples_before)
{
    if (r->settings.text_due && r->link.n.rx_messages > 0 && send_settings_text(r)) {
        r->settings.text_due = false;
    }
    if (r->settings.op != SETTINGS_OP_NONE && settings_stall_is_free(r, samples_before, clock_now(&r->clock))) {
        settings_write(r);
    }
}

/* After a write's stall, whether the driver's FIFO reads wait. The INT edges of the samples taken
 * during the stall were not seen, and the driver times such samples a period apart back from the
 * first stamp after them: right, unless an edge comes while it reads the count (that one's
 * sample may be counted or not: its stamp could be given to a counted sample, and every hidden
 * one would be a period late). So the reads wait for an edge and go on just after one (half a
 * period at most: the count is read first in a pass, in well under that), or after four periods
 * without one (the INT line may be dead). */
static bool settings_hold_imu(struct razor *r)
{
    struct settings *s = &r->settings;
    if (!s->imu_hold) {
        return false;
    }
    const uint32_t stamps = r->imu.stamps;
    const uint32_t now32 = hal_micros();
    /* signed: an interrupt's micros() may read a few us past the loop's (its own latency) */
    const bool fresh = stamps != s->hold_seen &&
                       (int32_t)(now32 - r->imu.stamp[(stamps - 1u) % IMU_STAMPS]) <= (int32_t)(r->imu.period_us / 2u);
    s->hold_seen = stamps;
    if (fresh || (int32_t)(now32 - s->hold_until) >= 0) {
        s->imu_hold = false;
    }
    return s->imu_hold;
}

/* When a held driver is next due: at once after a new edge, else when the hold ends. */
static uint64_t settings_hold_due(const struct razor *r)
{
    if (r->imu.stamps != r->settings.hold_seen) {
        return 0;
    }
    return clock_at(&r->clock, r->settings.hold_until);
}

/* ---- commands --------------------------------------------------------------------------- */

struct command {
    uint16_t id;
    float p1;
    float p2;
    uint8_t from_system;
    uint8_t from_component;
};

/* A whole number in [lo, hi] (NaN, infinities and fractions are not). */
static bool whole(float v, float lo, float hi)
{
    return isfinite(v) && v >= lo && v <= hi && v == (float)(int32_t)v;
}

static uint8_t set_interval(struct razor *r, const struct command *c)
{
    if (!whole(c->p1, 0.0f, MSGID_MAX) || !whole(c->p2, -1.0f, FLOAT_INT32_MAX)) {
        return MAV_RESULT_DENIED;
    }
    if ((uint32_t)c->p1 != MAVLINK_MSG_ID_HIGHRES_IMU) {
        return MAV_RESULT_DENIED; /* the only stream whose rate can be set */
    }
    r->interval_us = (int32_t)c->p2;
    r->slot = 0;
    stream_rate(r);
    return MAV_RESULT_ACCEPTED;
}

/* ---- resets ------------------------------------------------------------------------------ */

/* The kind of reset RCAUSE names, as razor_retained counts them; -1: a power-on (or unknown). */
static int reset_kind(uint8_t cause)
{
    if (cause & HAL_RESET_POWER_ON) {
        return -1;
    }
    if (cause & (HAL_RESET_BOD12 | HAL_RESET_BOD33)) {
        return RAZOR_RESET_BROWNOUT;
    }
    if (cause & HAL_RESET_WATCHDOG) {
        return RAZOR_RESET_WATCHDOG;
    }
    if (cause & HAL_RESET_EXTERNAL) {
        return RAZOR_RESET_PIN;
    }
    return (cause & HAL_RESET_SYSTEM) ? RAZOR_RESET_SOFTWARE : -1;
}

static const char *reset_name(uint8_t cause)
{
    static const char *const names[] = {"watchdog", "brownout", "reset pin", "software"};
    const int kind = reset_kind(cause);
    return kind >= 0 ? names[kind] : (cause & HAL_RESET_POWER_ON) ? "power-on" : "unknown";
}

static uint32_t retained_check(const struct razor_retained *k)
{
    uint32_t h = k->magic;
    for (int i = 0; i < 4; i++) {
        h = (h ^ k->resets[i]) * 16777619u; /* FNV-1a's step, a word at a time */
    }
    return h;
}

/* At boot: the resets since power-on counted, and where the run before ended (its clock, on to
 * its last data-ready interrupt, within a sample period of the reset) when RAM kept it. */
static void retained_boot(struct razor *r)
{
    struct razor_retained *k = r->kept;
    r->reset_cause = hal_reset_cause();
    if (k == NULL) {
        return;
    }
    if (!(r->reset_cause & HAL_RESET_POWER_ON) && k->magic == RAZOR_RETAINED_MAGIC && k->check == retained_check(k)) {
        const int32_t step = (int32_t)(k->stamp32 - k->time32);
        r->uptime_before = k->time + (step > 0 ? (uint32_t)step : 0u);
    } else {
        k->magic = RAZOR_RETAINED_MAGIC;
        for (int i = 0; i < 4; i++) {
            k->resets[i] = 0;
        }
    }
    const int kind = reset_kind(r->reset_cause);
    if (kind >= 0) {
        k->resets[kind]++;
    }
    k->check = retained_check(k);
    k->time = r->clock.time;
    k->time32 = r->clock.last;
    k->stamp32 = r->clock.last;
}

/* "reset by watchdog after 1800.123456 s (#2)": the cause, the device time the run before ended
 * at, and how many resets of the kind since power-on (protocol/resets.py reads it). */
static bool send_reset_text(struct razor *r)
{
    struct text t;
    text_init(&t);
    text_str(&t, "reset by ");
    text_str(&t, reset_name(r->reset_cause));
    const int kind = reset_kind(r->reset_cause);
    if (r->uptime_before) {
        const uint32_t frac = (uint32_t)(r->uptime_before % 1000000u);
        text_str(&t, " after ");
        text_uint(&t, (uint32_t)(r->uptime_before / 1000000u));
        text_str(&t, ".");
        for (uint32_t d = 100000u; d > 1u && frac < d; d /= 10u) {
            text_str(&t, "0");
        }
        text_uint(&t, frac);
        text_str(&t, " s");
    }
    if (kind >= 0 && r->kept) {
        text_str(&t, " (#");
        text_uint(&t, r->kept->resets[kind]);
        text_str(&t, ")");
    }
    return send_text(r, kind == RAZOR_RESET_SOFTWARE ? MAV_SEVERITY_NOTICE : MAV_SEVERITY_WARNING, &t);
}

/* The watchdog is fed by a pass whose drivers made progress (a transfer) or wait for their time, at
 * most every RAZOR_WATCHDOG_FEED_US: a loop that spins while a driver is stuck lets it reset the
 * MCU. The clock is kept for the next boot. */
static void keep_alive(struct razor *r, uint32_t transfers)
{
    const uint64_t now = clock_now(&r->clock);
    if (r->kept) {
        r->kept->time = r->clock.time;
        r->kept->time32 = r->clock.last;
    }
    const bool progress = r->imu.i2c.transfers + r->mag.i2c.transfers != transfers || imu_next_due(&r->imu, &r->clock) > now;
    if (progress && now - r->watchdog_fed >= RAZOR_WATCHDOG_FEED_US) {
        hal_watchdog_feed();
        r->watchdog_fed = now;
        r->watchdog_feeds++;
    }
}

static uint8_t request_message(const struct command *c)
{
    if (!whole(c->p1, 0.0f, MSGID_MAX)) {
        return MAV_RESULT_DENIED;
    }
    switch ((uint32_t)c->p1) {
    case MAVLINK_MSG_ID_AUTOPILOT_VERSION:
    case MAVLINK_MSG_ID_HEARTBEAT:
    case MAVLINK_MSG_ID_SYS_STATUS:
        return MAV_RESULT_ACCEPTED;
    case MAVLINK_MSG_ID_STATUSTEXT: /* param2 0: where the parameter values came from; 1: the last reset's cause */
        return whole(c->p2, 0.0f, 1.0f) ? MAV_RESULT_ACCEPTED : MAV_RESULT_DENIED;
    case MAVLINK_MSG_ID_PARAM_VALUE:
        return whole(c->p2, 0.0f, (float)(RAZOR_PARAM_COUNT - 1)) ? MAV_RESULT_ACCEPTED : MAV_RESULT_DENIED;
    case MAVLINK_MSG_ID_MESSAGE_INTERVAL:
        return whole(c->p2, 0.0f, 65535.0f) ? MAV_RESULT_ACCEPTED : MAV_RESULT_DENIED;
    default:
        return MAV_RESULT_DENIED;
    }
}

/* The message REQUEST_MESSAGE asked for, after its ACK. */
static void send_requested(struct razor *r, const struct command *c)
{
    switch ((uint32_t)c->p1) {
    case MAVLINK_MSG_ID_AUTOPILOT_VERSION:
        send_autopilot_version(r);
        return;
    case MAVLINK_MSG_ID_HEARTBEAT:
        send_heartbeat(r);
        return;
    case MAVLINK_MSG_ID_SYS_STATUS:
        send_sys_status(r);
        r->next_missing_report = 0; /* and what is missing, said at once */
        return;
    case MAVLINK_MSG_ID_PARAM_VALUE:
        send_param(r, (int)c->p2);
        return;
    case MAVLINK_MSG_ID_MESSAGE_INTERVAL:
        send_message_interval(r, (uint16_t)c->p2);
        return;
    case MAVLINK_MSG_ID_STATUSTEXT:
        if (c->p2 == 1.0f) {
            send_reset_text(r);
        } else {
            send_settings_text(r);
        }
        return;
    default:
        return;
    }
}

/* PREFLIGHT_STORAGE param1: 0 load the row, 1 store the values in it, 2 reset to the defaults and
 * erase it (3 and 4, sensor and module defaults: not from here; the other params are ignored). A
 * write waits for settings_poll, and so does its ACK (*later). */
static uint8_t storage(struct razor *r, const struct command *c, bool *later)
{
    if (!whole(c->p1, 0.0f, 4.0f)) {
        return MAV_RESULT_DENIED;
    }
    if (c->p1 > 2.0f) {
        return MAV_RESULT_UNSUPPORTED;
    }
    if (r->settings.op != SETTINGS_OP_NONE) {
        return MAV_RESULT_TEMPORARILY_REJECTED; /* a write still waits */
    }
    uint8_t row[HAL_NVM_ROW_BYTES];
    struct params stored;
    uint32_t stores = 0;
    hal_nvm_read(row);
    const enum settings_origin in_row = settings_decode(row, &stored, &stores);
    if (in_row == SETTINGS_FLASH) {
        r->settings.stores = stores;
    }
    if (c->p1 == 0.0f) {
        if (in_row != SETTINGS_FLASH) {
            struct text t;
            text_init(&t);
            text_str(&t, RAZOR_SETTINGS_NOT_LOADED);
            text_str(&t, settings_why(in_row));
            send_text(r, MAV_SEVERITY_WARNING, &t);
            return MAV_RESULT_FAILED;
        }
        settings_apply(r, &stored);
        r->settings.origin = SETTINGS_FLASH;
        r->settings.set_by_host = false;
        return MAV_RESULT_ACCEPTED;
    }
    if (c->p1 == 1.0f) {
        if (in_row == SETTINGS_FLASH && memcmp(&stored, &r->params, sizeof stored) == 0) {
            r->settings.origin = SETTINGS_FLASH; /* stored already: no wear, no stall */
            r->settings.set_by_host = false;
            return MAV_RESULT_ACCEPTED;
        }
        r->settings.op = SETTINGS_OP_STORE;
    } else {
        settings_apply(r, &r->defaults);
        r->settings.origin = SETTINGS_RESET;
        r->settings.set_by_host = false;
        if (settings_erased(row)) {
            return MAV_RESULT_ACCEPTED;
        }
        r->settings.op = SETTINGS_OP_ERASE;
    }
    r->settings.op_system = c->from_system;
    r->settings.op_component = c->from_component;
    *later = true;
    return MAV_RESULT_ACCEPTED;
}

static void on_command(struct razor *r, const struct command *c, uint64_t now)
{
    uint8_t result = MAV_RESULT_UNSUPPORTED;
    bool reply = false;
    r->n.commands++;
    switch (c->id) {
    case MAV_CMD_SET_MESSAGE_INTERVAL:
        result = set_interval(r, c);
        break;
    case MAV_CMD_GET_MESSAGE_INTERVAL:
        result = whole(c->p1, 0.0f, 65535.0f) ? MAV_RESULT_ACCEPTED : MAV_RESULT_DENIED;
        reply = result == MAV_RESULT_ACCEPTED;
        break;
    case MAV_CMD_REQUEST_MESSAGE:
        result = request_message(c);
        reply = result == MAV_RESULT_ACCEPTED;
        break;
    case MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        result = isfinite(c->p1) ? MAV_RESULT_ACCEPTED : MAV_RESULT_DENIED;
        reply = result == MAV_RESULT_ACCEPTED;
        break;
    case MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
        if (!whole(c->p1, 0.0f, 3.0f)) {
            result = MAV_RESULT_DENIED;
        } else if (c->p1 == 1.0f) {
            result = MAV_RESULT_ACCEPTED;
            r->reboot_pending = true;
            r->reboot_by = now + 100000u; /* time for the ACK to go out */
        } else {
            /* 0: nothing to do; 2, 3 (shutdown, bootloader): not from here */
            result = c->p1 == 0.0f ? MAV_RESULT_ACCEPTED : MAV_RESULT_UNSUPPORTED;
        }
        break;
    case MAV_CMD_PREFLIGHT_STORAGE: {
        bool later = false;
        result = storage(r, c, &later);
        if (later) {
            return; /* acknowledged when the row is written */
        }
        break;
    }
    default:
        break;
    }
    if (result == MAV_RESULT_DENIED) {
        r->n.commands_refused++;
    }
    send_ack(r, c->id, result, c->from_system, c->from_component);
    if (!reply) {
        return;
    }
    if (c->id == MAV_CMD_GET_MESSAGE_INTERVAL) {
        send_message_interval(r, (uint16_t)c->p1);
    } else if (c->id == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES) {
        send_autopilot_version(r);
    } else {
        send_requested(r, c);
    }
}

static void on_message(struct razor *r, const mavlink_message_t *m, uint64_t now)
{
    switch (m->msgid) {
    case MAVLINK_MSG_ID_PARAM_REQUEST_LIST: {
        mavlink_param_request_list_t p;
        mavlink_msg_param_request_list_decode(m, &p);
        if (for_me(p.target_system, p.target_component)) {
            r->param_next = 0;
        }
        return;
    }
    case MAVLINK_MSG_ID_PARAM_REQUEST_READ:
        on_param_request_read(r, m);
        return;
    case MAVLINK_MSG_ID_PARAM_SET:
        on_param_set(r, m);
        return;
    case MAVLINK_MSG_ID_COMMAND_LONG: {
        mavlink_command_long_t p;
        mavlink_msg_command_long_decode(m, &p);
        if (for_me(p.target_system, p.target_component)) {
            const struct command c = {p.command, p.param1, p.param2, m->sysid, m->compid};
            on_command(r, &c, now);
        }
        return;
    }
    case MAVLINK_MSG_ID_COMMAND_INT: {
        mavlink_command_int_t p;
        mavlink_msg_command_int_decode(m, &p);
        if (for_me(p.target_system, p.target_component)) {
            const struct command c = {p.command, p.param1, p.param2, m->sysid, m->compid};
            on_command(r, &c, now);
        }
        return;
    }
    case MAVLINK_MSG_ID_TIMESYNC: {
        mavlink_timesync_t p;
        mavlink_msg_timesync_decode(m, &p);
        if (p.tc1 == 0) { /* a request: answer with our time in ns */
            CTRL_BEGIN(r);
            mavlink_msg_timesync_pack_status(RAZOR_SYSTEM_ID, RAZOR_COMPONENT_ID, &st_, &msg_,
                                             (int64_t)(now * 1000u), p.ts1);
            CTRL_END(r, MAVLINK_MSG_ID_TIMESYNC_LEN);
        }
        return;
    }
    default:
        return; /* a ground station's HEARTBEAT, REQUEST_DATA_STREAM (ignored on purpose), ... */
    }
}

/* ---- the main loop ---------------------------------------------------------------------- */

/* Messages are taken while their answers have room: a host that sends faster than the USB takes
 * the answers out (a PARAM_SET flood: 37 bytes back for 25 in) is held back by USB's own flow
 * control, its bytes waiting in the endpoint, and no answer is dropped. */
static void receive(struct razor *r, uint64_t now)
{
    mavlink_message_t msg;
    while (link_ctrl_answerable(&r->link) && link_receive(&r->link, &msg)) {
        on_message(r, &msg, now);
    }
}

/* Whether the stream still waits for the magnetometer's first reading at time t: it starts with
 * it (or without it once the AK8963 is known to be missing, or the wait is over). */
static bool stream_waits(const struct razor *r, uint64_t t)
{
    return !r->mag_valid && r->mag.state != MAG_ABSENT && t < r->imu.since + RAZOR_MAG_WAIT_US;
}

/* One sample slot of the sensor. */
static void take_slot(struct razor *r, const struct sample *s)
{
    if (!razor_streaming(r) || stream_waits(r, sample_time(s))) {
        return;
    }
    const bool selected = r->slot == 0;
    r->slot = (r->slot + 1u) % r->every;
    if (!selected) {
        return;
    }
    r->emitted++;
    struct sample out = *s;
    if (r->mag_valid) {
        out.flags = SAMPLE_MAG_VALID | (r->mag_fresh ? SAMPLE_MAG_FRESH : 0u);
        memcpy(out.mag, r->mag_counts, sizeof out.mag);
        out.scale = (uint8_t)(out.scale | (r->mag.applied.bit16 ? 0x10u : 0u));
        r->mag_fresh = false;
    }
    count_drops(r, ring_push(&r->ring, &out));
}

/* Sample slots the sensor lost (before the stream began they were never its own). */
static void lose_slots(struct razor *r, uint32_t lost, uint64_t now)
{
    if (!razor_streaming(r) || lost == 0 || stream_waits(r, now)) {
        return;
    }
    const uint32_t first = (r->every - r->slot) % r->every; /* the first selected of them */
    const uint32_t selected = lost > first ? (lost - 1u - first) / r->every + 1u : 0u;
    r->slot = (uint32_t)((r->slot + (uint64_t)lost) % r->every);
    r->emitted += selected;
    r->n.skipped_sensor += selected;
}

/* The sample slots a reset of the IMU driver lost (the chip reset itself, or stopped answering):
 * the sample periods from the last sample before it to the first after, as the host counts them. */
static void count_outage(struct razor *r, const struct imu_batch *b, uint64_t now)
{
    const uint64_t period = r->imu.period_us;
    const uint64_t t = sample_time(&b->sample[0]);
    const uint64_t slots = t > r->last_sample_time ? (t - r->last_sample_time + period / 2u) / period : 0u;
    if (slots > 1u) {
        lose_slots(r, (uint32_t)(slots - 1u), now);
    }
    r->sensor_outage = false;
}

static void sense(struct razor *r)
{
    const uint64_t now = clock_now(&r->clock);
    bus_service(&r->bus, now);
    if (r->bus.n.recoveries != r->bus_recoveries_seen) {
        r->bus_recoveries_seen = r->bus.n.recoveries; /* what the chips held meanwhile is not known */
        imu_restore(&r->imu, now);
        mag_restart(&r->mag, now);
    }
    if (r->imu.n.resets != r->imu_resets_seen) {
        r->imu_resets_seen = r->imu.n.resets; /* the bypass to the AK8963 went with the reset */
        mag_restart(&r->mag, now);
        r->sensor_outage = r->last_sample_time != 0;
    }
    if (mag_poll(&r->mag, &r->bus, now, imu_running(&r->imu))) {
        memcpy(r->mag_counts, r->mag.counts, sizeof r->mag_counts);
        r->mag_valid = true;
        r->mag_fresh = true;
    }
    struct imu_batch batch;
    if (settings_hold_imu(r)) {
        batch.count = 0;
        batch.lost_before = 0;
    } else {
        imu_poll(&r->imu, &r->bus, &r->clock, &batch);
    }
    lose_slots(r, batch.lost_before, now);
    if (r->last_sample_time) {
        r->last_sample_time += (uint64_t)batch.lost_before * r->imu.period_us;
    }
    if (r->sensor_outage && batch.count) {
        count_outage(r, &batch, now);
    }
    for (uint8_t i = 0; i < batch.count; i++) {
        take_slot(r, &batch.sample[i]);
    }
    if (batch.count) {
        r->last_sample_time = sample_time(&batch.sample[batch.count - 1]);
    }
}

static void missing_text(const struct razor *r, struct text *t)
{
    text_init(t);
    if (r->imu.absence != IMU_FOUND) {
        text_str(t, "MPU-9250 not found: ");
        if (r->imu.absence == IMU_NO_ANSWER) {
            text_str(t, "no answer at 0x68");
        } else {
            text_str(t, "WHO_AM_I ");
            text_hex8(t, r->imu.who_am_i);
            text_str(t, ", want 0x71");
        }
    } else if (imu_running(&r->imu) && r->mag.absence != IMU_FOUND) {
        text_str(t, "AK8963 not found: ");
        if (r->mag.absence == IMU_NO_ANSWER) {
            text_str(t, "no answer at 0x0c");
        } else {
            text_str(t, "WIA ");
            text_hex8(t, r->mag.wia);
            text_str(t, ", want 0x48");
        }
    }
}

/* The share of the last second the loop spent in passes that did something (per mille). */
static void measure_load(struct razor *r, uint64_t now)
{
    const uint64_t span = now - r->busy_since;
    r->load_permille = span ? (uint16_t)(r->busy_us * 1000u / span > 1000u ? 1000u : r->busy_us * 1000u / span) : 0u;
    r->busy_us = 0;
    r->busy_since = now;
}

static void report(struct razor *r, uint64_t now)
{
    if (now >= r->next_heartbeat) {
        measure_load(r, now);
        r->n.heartbeats++; /* due; ctrl_dropped counts any the queue had no room for */
        send_heartbeat(r);
        send_sys_status(r);
        r->next_heartbeat += RAZOR_HEARTBEAT_US;
        if (r->next_heartbeat <= now) {
            r->next_heartbeat = now + RAZOR_HEARTBEAT_US;
        }
    }
    while (r->param_next >= 0 && link_ctrl_room(&r->link, MAVLINK_MSG_ID_PARAM_VALUE_LEN)) {
        send_param(r, r->param_next);
        r->param_next = (int16_t)(r->param_next + 1 < RAZOR_PARAM_COUNT ? r->param_next + 1 : -1);
    }
    if (r->unreported_drops && now - r->last_drop_report >= RAZOR_DROP_REPORT_US) {
        struct text t;
        text_init(&t);
        text_str(&t, "tx buffer full: dropped ");
        text_uint(&t, r->unreported_drops);
        text_str(&t, " samples");
        r->last_drop_report = now; /* no host there, or no room: again in a second */
        if (link_host_present(&r->link) && send_text(r, MAV_SEVERITY_WARNING, &t)) {
            r->unreported_drops = 0;
        }
    }
    if (r->imu.absence == IMU_FOUND && r->mag.absence == IMU_FOUND) {
        r->next_missing_report = 0; /* (the usual case: no text made, nothing cleared) */
        return;
    }
    struct text missing;
    missing_text(r, &missing);
    if (missing.len == 0) {
        r->next_missing_report = 0;
    } else if (now >= r->next_missing_report) {
        const bool sent = send_text(r, MAV_SEVERITY_CRITICAL, &missing);
        r->next_missing_report = now + (sent ? RAZOR_MISSING_REPORT_US : RAZOR_DROP_REPORT_US);
    }
}

/* Control frames first, then samples, as the USB queue has room: its room comes back only as the
 * host collects packets (link_pump), so that is the pass's byte budget. */
static void transmit(struct razor *r)
{
    link_pump(&r->link);
    if (link_flush(&r->link)) {
        const struct sample *s;
        while ((s = ring_peek(&r->ring)) != NULL && link_send_sample(&r->link, s, (const float(*)[3])r->mag.scale)) {
            ring_pop(&r->ring);
            r->n.samples_sent++;
            link_pump(&r->link);
        }
    }
    link_pump(&r->link);
}

/* What a pass does that takes the CPU or the bus: transfers, bytes in, frames out. */
static uint32_t work_done(const struct razor *r)
{
    return r->imu.i2c.transfers + r->mag.i2c.transfers + r->link.n.rx_bytes + r->link.n.frames_sent +
           r->link.n.usb_packets;
}

void razor_poll(struct razor *r)
{
    const uint64_t now = clock_now(&r->clock);
    const uint32_t work = work_done(r);
    const uint32_t transfers = r->imu.i2c.transfers + r->mag.i2c.transfers;
    const uint32_t samples_before = r->imu.n.samples;
    link_begin_pass(&r->link);
    receive(r, now);
    sense(r);
    settings_poll(r, samples_before);
    report(r, now);
    transmit(r);
    const uint64_t took = clock_now(&r->clock) - now;
    if (work_done(r) != work) { /* a pass that found nothing to do is the loop idling */
        r->busy_us += took;
    }
    if (took > r->pass_us_max) {
        r->pass_us_max = took < UINT32_MAX ? (uint32_t)took : UINT32_MAX;
    }
    keep_alive(r, transfers);
    if (r->reboot_pending && (link_idle(&r->link) || now >= r->reboot_by)) {
        hal_reboot();
    }
}

void razor_data_ready(struct razor *r)
{
    const uint32_t now32 = hal_micros();
    imu_data_ready(&r->imu, now32);
    if (r->kept) {
        r->kept->stamp32 = now32;
    }
}

static uint64_t earlier(uint64_t a, uint64_t b)
{
    return a < b ? a : b;
}

uint64_t razor_next_due(const struct razor *r)
{
    uint64_t due = earlier(r->next_heartbeat, bus_next_due(&r->bus));
    if (r->bus.user == BUS_NOBODY) { /* a driver that wants the bus waits for its transfer's end */
        due = earlier(due, r->settings.imu_hold ? settings_hold_due(r) : imu_next_due(&r->imu, &r->clock));
        if (imu_running(&r->imu)) {
            due = earlier(due, mag_next_due(&r->mag));
        }
    }
    if (r->unreported_drops) {
        due = earlier(due, r->last_drop_report + RAZOR_DROP_REPORT_US);
    }
    if (r->next_missing_report) {
        due = earlier(due, r->next_missing_report);
    }
    if (r->reboot_pending) {
        due = earlier(due, r->reboot_by);
    }
    return earlier(due, r->watchdog_fed + RAZOR_WATCHDOG_FEED_US);
}

void razor_init(struct razor *r, const struct razor_boot *boot)
{
    memset(r, 0, sizeof *r);
    clock_init(&r->clock, hal_micros());
    const uint64_t now = r->clock.time;
    r->kept = boot ? boot->retained : NULL;
    retained_boot(r);
    params_init(&r->params);
    if (boot && boot->params) {
        for (int i = 0; i < RAZOR_PARAM_COUNT; i++) {
            if (params_valid(i, boot->params[i])) {
                r->params.value[i] = boot->params[i];
            }
        }
    }
    r->defaults = r->params;
    settings_boot(r);
    hal_serial_number(r->serial);
    link_init(&r->link);
    bus_init(&r->bus);
    ring_init(&r->ring, (uint16_t)params_get(&r->params, RAZOR_P_IMU_TX_BUF));
    const struct imu_settings imu = imu_settings_of(&r->params);
    imu_init(&r->imu, &imu, now);
    const struct mag_settings mag = mag_settings_of(&r->params);
    mag_init(&r->mag, &mag, now);
    r->interval_us = boot && boot->stream_on_boot ? 0 : -1;
    r->every = 1;
    stream_rate(r);
    r->param_next = -1;
    r->next_heartbeat = now;
    r->busy_since = now;
    hal_watchdog_start(RAZOR_WATCHDOG_MS);
    r->watchdog_fed = now;
    if (!(r->reset_cause & HAL_RESET_POWER_ON)) {
        send_reset_text(r); /* queued until a host is there */
    }
}

/* ---- counters --------------------------------------------------------------------------- */

#define COUNTERS(X)                                                                              \
    X(samples_read, r->imu.n.samples)                                                           \
    X(samples_emitted, r->emitted)                                                              \
    X(samples_sent, r->n.samples_sent)                                                          \
    X(dropped_overflow, r->n.dropped_overflow)                                                  \
    X(skipped_sensor, r->n.skipped_sensor)                                                      \
    X(samples_pending, r->ring.count)                                                           \
    X(imu_lost, r->imu.n.lost)                                                                  \
    X(imu_resets, r->imu.n.resets)                                                              \
    X(imu_i2c_errors, r->imu.i2c.errors)                                                        \
    X(imu_fifo_resets, r->imu.n.fifo_resets)                                                    \
    X(imu_unstamped, r->imu.n.unstamped)                                                        \
    X(imu_transfers, r->imu.i2c.transfers)                                                      \
    X(load_permille, r->load_permille)                                                          \
    X(pass_us_max, r->pass_us_max)                                                              \
    X(imu_register_mismatches, r->imu.n.register_mismatches)                                    \
    X(i2c_transfers, r->bus.n.transfers)                                                        \
    X(i2c_nacks, r->bus.n.nacks)                                                                \
    X(i2c_errors, r->bus.n.errors)                                                              \
    X(i2c_timeouts, r->bus.n.timeouts)                                                          \
    X(i2c_bus_recovers, r->bus.n.recoveries)                                                    \
    X(i2c_bus_recover_tries, r->bus.n.recover_tries)                                            \
    X(i2c_bus_stuck_us_max, r->bus.longest_stuck_us)                                            \
    X(mag_samples, r->mag.n.samples)                                                            \
    X(mag_overflows, r->mag.n.overflows)                                                        \
    X(mag_overruns, r->mag.n.overruns)                                                          \
    X(mag_resets, r->mag.n.resets)                                                              \
    X(mag_i2c_errors, r->mag.i2c.errors)                                                        \
    X(mag_register_mismatches, r->mag.n.register_mismatches)                                    \
    X(rx_bytes, r->link.n.rx_bytes)                                                             \
    X(rx_messages, r->link.n.rx_messages)                                                       \
    X(rx_errors, r->link.n.rx_errors)                                                           \
    X(ctrl_dropped, r->link.n.ctrl_dropped)                                                     \
    X(frames_sent, r->link.n.frames_sent)                                                       \
    X(usb_packets, r->link.n.usb_packets)                                                       \
    X(usb_queued_samples, r->link.tx_samples)                                                   \
    X(usb_cut_frames, r->link.n.usb_cut)                                                        \
    X(usb_cut_samples, r->link.n.samples_cut)                                                   \
    X(param_rejects, r->n.param_rejects)                                                        \
    X(commands, r->n.commands)                                                                  \
    X(commands_refused, r->n.commands_refused)                                                  \
    X(heartbeats, r->n.heartbeats)                                                              \
    X(reset_cause, r->reset_cause)                                                              \
    X(resets_watchdog, r->kept ? r->kept->resets[RAZOR_RESET_WATCHDOG] : 0u)                    \
    X(resets_brownout, r->kept ? r->kept->resets[RAZOR_RESET_BROWNOUT] : 0u)                    \
    X(resets_pin, r->kept ? r->kept->resets[RAZOR_RESET_PIN] : 0u)                              \
    X(resets_software, r->kept ? r->kept->resets[RAZOR_RESET_SOFTWARE] : 0u)                    \
    X(watchdog_feeds, r->watchdog_feeds) \
    X(settings_writes, r->settings.n.writes)                                                    \
    X(settings_write_failures, r->settings.n.write_failures)

#define COUNTER_VALUE(name, expr) (uint32_t)(expr),
#define COUNTER_NAME(name, expr) #name,

static const char *const counter_names[] = {COUNTERS(COUNTER_NAME)};

size_t razor_counters(const struct razor *r, uint32_t *out, size_t cap)
{
    const uint32_t values[] = {COUNTERS(COUNTER_VALUE)};
    const size_t n = sizeof values / sizeof values[0];
    size_t k = 0;
    for (; k < n && k < cap; k++) {
        out[k] = values[k];
    }
    return k;
}

const char *razor_counter_name(size_t index)
{
    return index < sizeof counter_names / sizeof counter_names[0] ? counter_names[index] : NULL;
}
