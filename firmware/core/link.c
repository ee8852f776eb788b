#include "link.h"

#include <string.h>

#include "hal.h"
#include "razor_tables.h"

void link_init(struct link *link)
{
    memset(link, 0, sizeof *link);
}

void link_begin_pass(struct link *link)
{
    link->rx_budget = RAZOR_RX_PER_POLL;
}

/* One byte into the parser, as mavlink_parse_char does it: a refused frame is dropped, and if the
 * byte that ended it is a start byte, a new frame starts there. */
static bool link_parse(struct link *link, uint8_t c, mavlink_message_t *msg)
{
    mavlink_status_t status;
    const uint8_t result = mavlink_frame_char_buffer(&link->rx_buffer, &link->rx_status, c, msg, &status);
    if (result == MAVLINK_FRAMING_OK) {
        /* longer than the message can be (or, in MAVLink 1, not its length): a chance CRC match */
        const uint8_t longest = mavlink_max_message_length(msg);
        if (msg->len > longest || (msg->magic == MAVLINK_STX_MAVLINK1 && msg->len != longest)) {
            link->n.rx_errors++;
            return false;
        }
        link->n.rx_messages++;
        return true;
    }
    if (result == MAVLINK_FRAMING_BAD_CRC || result == MAVLINK_FRAMING_BAD_SIGNATURE) {
        link->n.rx_errors++;
        link->rx_status.msg_received = MAVLINK_FRAMING_INCOMPLETE;
        link->rx_status.parse_state = MAVLINK_PARSE_STATE_IDLE;
        if (c == MAVLINK_STX) {
            link->rx_status.parse_state = MAVLINK_PARSE_STATE_GOT_STX;
            link->rx_buffer.len = 0;
            mavlink_start_checksum(&link->rx_buffer);
        }
    }
    return false;
}

bool link_receive(struct link *link, mavlink_message_t *msg)
{
    for (;;) {
        while (link->chunk_pos < link->chunk_len) {
            if (link_parse(link, link->chunk[link->chunk_pos++], msg)) {
                return true;
            }
        }
        if (link->rx_budget == 0) {
            return false;
        }
        const size_t want = link->rx_budget < RAZOR_RX_CHUNK ? link->rx_budget : RAZOR_RX_CHUNK;
        const size_t got = hal_usb_read(link->chunk, want);
        link->chunk_len = (uint8_t)got;
        link->chunk_pos = 0;
        link->rx_budget = (uint16_t)(link->rx_budget - got);
        link->n.rx_bytes += (uint32_t)got;
        if (got == 0) {
            link->rx_budget = 0;
            return false;
        }
    }
}

bool link_ctrl_room(const struct link *link, uint16_t payload_len)
{
    const uint16_t frame = (uint16_t)(payload_len + MAVLINK_NUM_NON_PAYLOAD_BYTES);
    return link->frames < RAZOR_CTRL_FRAMES && link->ctrl_len + frame <= RAZOR_CTRL_BYTES;
}

bool link_ctrl_commit(struct link *link, const mavlink_message_t *msg, const mavlink_status_t *st,
                      uint16_t payload_len)
{
    if (!link_ctrl_room(link, payload_len)) {
        link->n.ctrl_dropped++;
        return false;
    }
    const uint16_t len = mavlink_msg_to_send_buffer(&link->ctrl[link->ctrl_len], msg);
    link->ctrl_len = (uint16_t)(link->ctrl_len + len);
    link->frame_len[link->frames++] = len;
    link->tx_status = *st;
    return true;
}

/* ---- the USB queue ----------------------------------------------------------------------- */

enum { TX_MASK = RAZOR_USB_TX_BYTES - 1 };
_Static_assert((RAZOR_USB_TX_BYTES & TX_MASK) == 0 && RAZOR_USB_TX_BYTES <= 32768, "a power of two");

static uint16_t tx_room(const struct link *link)
{
    return (uint16_t)(RAZOR_USB_TX_BYTES - link->tx_len);
}

static void tx_put(struct link *link, const uint8_t *data, uint16_t len)
{
    const uint16_t at = (uint16_t)((link->tx_head + link->tx_len) & TX_MASK);
    const uint16_t first = (uint16_t)(RAZOR_USB_TX_BYTES - at < len ? RAZOR_USB_TX_BYTES - at : len);
    memcpy(&link->tx[at], data, first);
    memcpy(link->tx, data + first, (size_t)(len - first));
    link->tx_len = (uint16_t)(link->tx_len + len);
    link->n.frames_sent++;
}

static uint8_t tx_at(const struct link *link, uint16_t offset)
{
    return link->tx[(link->tx_head + offset) & TX_MASK];
}

bool link_flush(struct link *link)
{
    uint16_t start = 0;
    uint8_t moved = 0;
    while (link_host_present(link) && moved < link->frames && link->frame_len[moved] <= tx_room(link)) {
        tx_put(link, &link->ctrl[start], link->frame_len[moved]);
        start = (uint16_t)(start + link->frame_len[moved]);
        moved++;
    }
    if (moved) {
        memmove(link->ctrl, &link->ctrl[start], (size_t)(link->ctrl_len - start));
        memmove(link->frame_len, &link->frame_len[moved], (size_t)(link->frames - moved) * sizeof link->frame_len[0]);
        link->ctrl_len = (uint16_t)(link->ctrl_len - start);
        link->frames = (uint8_t)(link->frames - moved);
    }
    return link->frames == 0;
}

/* The host went away: what the queue holds is given up (counted), the rest of a frame the bank
 * has taken part of with it, so a new host's stream starts at a frame, and with the ring's
 * samples: what the ring then drops for want of a host falls between the last sample the old
 * host had and the first the new one gets, where the host sees the port was gone. */
static void give_up_queue(struct link *link)
{
    if (link->tx_len == 0) {
        return;
    }
    uint16_t at = link->front_left;
    link->n.usb_cut += link->front_left ? 1u : 0u;
    while (at < link->tx_len) { /* the whole frames behind it */
        at = (uint16_t)(at + tx_at(link, (uint16_t)(at + 1)) + MAVLINK_NUM_NON_PAYLOAD_BYTES);
        link->n.usb_cut++;
    }
    link->n.samples_cut += link->tx_samples;
    link->tx_samples = 0;
    link->tx_head = (uint16_t)((link->tx_head + link->tx_len) & TX_MASK);
    link->tx_len = 0;
    link->front_left = 0;
}

void link_pump(struct link *link)
{
    for (;;) {
        const enum hal_usb_state state = hal_usb_state();
        link->host = (uint8_t)state;
        if (state == HAL_USB_NO_HOST) {
            give_up_queue(link);
        }
        if (state != HAL_USB_FREE || link->tx_len == 0) {
            return;
        }
        /* the next packet: the queue's next bytes, the frames they end counted as they go; sent
         * from the queue itself unless it runs across the ring's end */
        uint8_t packet[HAL_USB_PACKET];
        const uint16_t whole = link->tx_len < HAL_USB_PACKET ? link->tx_len : HAL_USB_PACKET;
        const bool in_place = link->tx_head + whole <= RAZOR_USB_TX_BYTES;
        uint16_t n = 0, head = link->tx_head, left = link->front_left, samples = link->tx_samples;
        bool sample = link->front_sample;
        while (n < HAL_USB_PACKET && n < link->tx_len) {
            if (left == 0) { /* a frame starts: MAVLink 2, unsigned (the core never signs) */
                left = (uint16_t)(tx_at(link, (uint16_t)(n + 1)) + MAVLINK_NUM_NON_PAYLOAD_BYTES);
                sample = tx_at(link, (uint16_t)(n + 7)) == MAVLINK_MSG_ID_HIGHRES_IMU && tx_at(link, (uint16_t)(n + 8)) == 0 &&
                         tx_at(link, (uint16_t)(n + 9)) == 0;
            }
            uint16_t take = (uint16_t)(HAL_USB_PACKET - n);
            take = take < left ? take : left;
            const uint16_t to_end = (uint16_t)(RAZOR_USB_TX_BYTES - head);
            take = take < to_end ? take : to_end;
            if (!in_place) {
                memcpy(&packet[n], &link->tx[head], take);
            }
            head = (uint16_t)((head + take) & TX_MASK);
            n = (uint16_t)(n + take);
            left = (uint16_t)(left - take);
            if (left == 0 && sample) {
                samples--;
            }
        }
        if (hal_usb_send(in_place ? &link->tx[link->tx_head] : packet, n) != n) {
            return; /* it went away meanwhile: the next pump sees it */
        }
        link->tx_head = head;
        link->tx_len = (uint16_t)(link->tx_len - n);
        link->front_left = left;
        link->front_sample = sample;
        link->tx_samples = samples;
        link->n.usb_packets++;
    }
}

/* counts -> SI in single precision, as protocol.sensors.counts_to_si, turned into body axes */
static void to_body(const int16_t chip[3], const int8_t axes[3][2], const float scale[3], float out[3])
{
    for (int i = 0; i < 3; i++) {
        const int k = axes[i][0];
        const float v = (float)chip[k] * scale[k];
        out[i] = axes[i][1] < 0 ? -v : v;
    }
}

bool link_send_sample(struct link *link, const struct sample *s, const float mag_scale[2][3])
{
    enum { FRAME_MAX = MAVLINK_MSG_ID_HIGHRES_IMU_LEN + MAVLINK_NUM_NON_PAYLOAD_BYTES };
    if (!link_ctrl_empty(link) || tx_room(link) < FRAME_MAX || !link_host_present(link)) {
        return false; /* (with no host there, the sample waits in the ring) */
    }
    const float g = RAZOR_GYRO_SCALE[s->scale & 3u];
    const float a = RAZOR_ACCEL_SCALE[(s->scale >> 2) & 3u];
    const float gyro_scale[3] = {g, g, g};
    const float accel_scale[3] = {a, a, a};
    float accel[3], gyro[3], mag[3] = {0.0f, 0.0f, 0.0f};
    to_body(s->accel, RAZOR_IMU_AXES, accel_scale, accel);
    to_body(s->gyro, RAZOR_IMU_AXES, gyro_scale, gyro);
    uint16_t fields = 0x0007u | 0x0038u | 0x1000u; /* accel, gyro, temperature */
    if (s->flags & SAMPLE_MAG_VALID) {
        to_body(s->mag, RAZOR_MAG_AXES, mag_scale[(s->scale & 0x10u) ? 1 : 0], mag);
        if (s->flags & SAMPLE_MAG_FRESH) {
            fields |= 0x01C0u;
        }
    }
    const float temp = (float)s->temp * RAZOR_TEMP_SCALE + RAZOR_TEMP_OFFSET_DEGC;
#if RAZOR_NAIVE_TIME
    const uint64_t time_usec = (uint32_t)sample_time(s); /* the 32-bit micros() itself */
#else
    const uint64_t time_usec = sample_time(s);
#endif
    mavlink_message_t msg;
    mavlink_msg_highres_imu_pack_status(RAZOR_SYSTEM_ID, RAZOR_COMPONENT_ID, &link->tx_status, &msg,
                                        time_usec, accel[0], accel[1], accel[2], gyro[0], gyro[1],
                                        gyro[2], mag[0], mag[1], mag[2], 0.0f, 0.0f, 0.0f, temp,
                                        fields, 0);
    const uint16_t at = (uint16_t)((link->tx_head + link->tx_len) & TX_MASK);
    if (RAZOR_USB_TX_BYTES - at >= FRAME_MAX) { /* packed in place (the usual case) */
        link->tx_len = (uint16_t)(link->tx_len + mavlink_msg_to_send_buffer(&link->tx[at], &msg));
        link->n.frames_sent++;
    } else {
        uint8_t buf[MAVLINK_MAX_PACKET_LEN];
        tx_put(link, buf, mavlink_msg_to_send_buffer(buf, &msg));
    }
    link->tx_samples++;
    return true;
}
