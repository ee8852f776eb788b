/*
 * link: MAVLink 2 over the USB serial port, with the generated C library.
 *
 * Receiving: bytes from hal_usb_read through the library's frame parser (its state in this
 * struct, mavlink_frame_char_buffer), a bounded number per pass. Sending: control messages
 * (acknowledgements, parameter values, text) are packed into a small queue and go first, whole
 * frames only; samples are packed only when the control queue is empty, so sequence numbers reach
 * the wire in order. A frame that does not fit in the control queue is not packed at all (counted),
 * so no sequence number is spent on a frame that is never sent.
 *
 * Frames go out through the USB queue (RAZOR_USB_TX_BYTES): a frame enters it whole, and
 * link_pump moves it on one USB packet at a time (packets run across frames), only while the
 * endpoint's bank is free (hal_usb_state), so nothing waits for the host. The queue's room is the
 * byte budget of a pass: it comes back only as the host collects packets, so a host that stops
 * reading stops the samples' packing, and the ring (ring.h) then drops its oldest. When the host
 * goes away, what the queue holds is given up (counted: at most RAZOR_USB_TX_BYTES, 13 samples),
 * so the next host's stream starts at a frame, and a gap the ring leaves meanwhile falls where the
 * host sees its port was gone.
 */
#ifndef RAZOR_LINK_H
#define RAZOR_LINK_H

#include <stdbool.h>
#include <stdint.h>

#include "razor_config.h"
#include "razor_mavlink.h"
#include "sample.h"

struct link_counters {
    uint32_t rx_bytes;
    uint32_t rx_messages;
    uint32_t rx_errors;     /* frames refused by the parser: bad CRC, impossible length */
    uint32_t ctrl_dropped;  /* control messages that found the queue full */
    uint32_t frames_sent;   /* frames into the USB queue */
    uint32_t usb_packets;   /* packets put in the USB bank */
    uint32_t usb_cut;       /* frames given up (whole or their rest): the host went away */
    uint32_t samples_cut;   /* ... of them samples (HIGHRES_IMU) */
};

struct link {
    mavlink_status_t rx_status;
    mavlink_message_t rx_buffer;
    mavlink_status_t tx_status;
    uint8_t chunk[RAZOR_RX_CHUNK];
    uint8_t chunk_len;
    uint8_t chunk_pos;
    uint16_t rx_budget; /* bytes still to parse in this pass */
    uint8_t ctrl[RAZOR_CTRL_BYTES];
    uint16_t ctrl_len;
    uint16_t frame_len[RAZOR_CTRL_FRAMES];
    uint8_t frames;
    /* the USB queue, a ring of whole frames but for the one the bank has taken part of */
    uint8_t tx[RAZOR_USB_TX_BYTES];
    uint16_t tx_head;    /* the next byte for the bank */
    uint16_t tx_len;
    uint16_t front_left; /* bytes of the frame at the head not yet in the bank (0: at a frame) */
    bool front_sample;   /* that frame is a sample */
    uint16_t tx_samples; /* samples in the queue not yet wholly in the bank */
    uint8_t host;        /* enum hal_usb_state, as the last pump saw it */
    struct link_counters n;
};

void link_init(struct link *link);

/* Start a pass of the main loop: at most RAZOR_RX_PER_POLL bytes are parsed in it. */
void link_begin_pass(struct link *link);

/* The next message from the host, or false when no whole one has arrived (in this pass). */
bool link_receive(struct link *link, mavlink_message_t *msg);

/* Whether the control queue has room for a received message's answers (RAZOR_CTRL_ANSWER). */
static inline bool link_ctrl_answerable(const struct link *link)
{
    return link->frames + RAZOR_CTRL_ANSWER_FRAMES <= RAZOR_CTRL_FRAMES &&
           link->ctrl_len + RAZOR_CTRL_ANSWER_BYTES <= RAZOR_CTRL_BYTES;
}

/* Whether a control frame of len bytes (payload) fits in the queue now. */
bool link_ctrl_room(const struct link *link, uint16_t payload_len);

/* Queue a control message packed with a copy of link->tx_status (st): the queue takes the frame
 * and the new sequence state, or neither (counted in ctrl_dropped). */
bool link_ctrl_commit(struct link *link, const mavlink_message_t *msg, const mavlink_status_t *st,
                      uint16_t payload_len);

/* Move queued control frames into the USB queue while they fit and a host is there (the last
 * pump saw one); true when none is left. */
bool link_flush(struct link *link);

static inline bool link_ctrl_empty(const struct link *link)
{
    return link->frames == 0;
}

/* Pack one sample as HIGHRES_IMU into the USB queue if it fits now and a host is there; mag_scale:
 * gauss per raw AK8963 count at 14 and 16 bit, per AK8963 axis. */
bool link_send_sample(struct link *link, const struct sample *s, const float mag_scale[2][3]);

/* Put packets of the USB queue in the endpoint's bank while it is free; never waits. */
void link_pump(struct link *link);

/* Whether a host had the port open at the last pump. */
static inline bool link_host_present(const struct link *link)
{
    return link->host != 0; /* HAL_USB_NO_HOST */
}

/* Nothing left to send: the control queue and the USB queue are empty. */
static inline bool link_idle(const struct link *link)
{
    return link->frames == 0 && link->tx_len == 0;
}

#endif /* RAZOR_LINK_H */
