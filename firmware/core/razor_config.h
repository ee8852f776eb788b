/*
 * Sizes of the firmware's fixed buffers, and the MAVLink C library's configuration.
 *
 * RAM on the SAMD21G18: 32 KB. The largest user is the transmit ring (RAZOR_RING_SAMPLES samples
 * of 28 bytes: 14 KB); the MAVLink buffers take about 0.9 KB, the control queue and the USB queue
 * 1 KB each; the stack and the Arduino core keep the rest (docs/firmware.md has the measured
 * budget).
 */
#ifndef RAZOR_CONFIG_H
#define RAZOR_CONFIG_H

#define RAZOR_RING_SAMPLES 512      /* transmit ring; IMU_TX_BUF sets how much of it is used */
#define RAZOR_CTRL_BYTES 1024       /* packed control frames (ACKs, PARAM_VALUEs, ...) waiting */
#define RAZOR_CTRL_FRAMES 24        /* ... and how many of them */
#define RAZOR_CTRL_ANSWER_FRAMES 3  /* what one received message may be answered with at most: */
#define RAZOR_CTRL_ANSWER_BYTES 300 /* an ACK and AUTOPILOT_VERSION (90 bytes), a text */
#define RAZOR_USB_TX_BYTES 1024     /* frames on their way to the USB bank (a power of two): 13 samples' */
#define RAZOR_RX_CHUNK 64           /* bytes taken from USB per read */
#define RAZOR_RX_PER_POLL 512       /* at most this many bytes parsed per pass of the main loop */
#define RAZOR_IMU_READS_PER_POLL 8  /* FIFO samples read per pass at most, in one burst (the FIFO holds 36) */
#define RAZOR_FIFO_BATCH_US 2000u   /* the FIFO is read when it holds this much (1 kHz: two samples) */
#define RAZOR_FIFO_FALLBACK_PERIODS 4u /* ... or this many periods after the last count without an edge */
#define RAZOR_TEXT_MAX 50           /* STATUSTEXT text, MAVLink's char[50] */

/* Build option: send the 32-bit micros() as time_usec, as a naive firmware would (wraps every
 * 71.6 minutes); the emulator's `naive` fault runs this build. */
#ifndef RAZOR_NAIVE_TIME
#define RAZOR_NAIVE_TIME 0
#endif

#define RAZOR_SYSTEM_ID 1
#define RAZOR_COMPONENT_ID 200      /* MAV_COMP_ID_IMU */

#define RAZOR_HEARTBEAT_US 1000000u
#define RAZOR_DROP_REPORT_US 1000000u  /* tx-buffer STATUSTEXT at most once a second */
#define RAZOR_MISSING_REPORT_US 5000000u /* a missing sensor is named again every 5 s */
#define RAZOR_REGISTER_CHECK_US 100000u  /* one configuration register read back every 100 ms */
#define RAZOR_PROBE_RETRY_US 1000000u    /* a missing sensor is looked for again every second */
#define RAZOR_FAILURES_MAX 10            /* failed transfers in a row before a driver resets */
#define RAZOR_MAG_WAIT_US 300000u        /* at boot, samples wait this long for the magnetometer */
#define RAZOR_WATCHDOG_MS 250u           /* the watchdog's timeout (256 cycles of its 1.024 kHz clock) */
#define RAZOR_WATCHDOG_FEED_US 50000u    /* fed at most this often, by a pass whose drivers made progress */
#define RAZOR_RETAINED_MAGIC 0x52535431u /* "RST1" */

#endif /* RAZOR_CONFIG_H */
