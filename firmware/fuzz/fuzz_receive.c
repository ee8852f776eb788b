/*
 * fuzz_receive: libFuzzer's entry point on the firmware core's input path (link.c's parser,
 * razor.c's messages, commands, parameters, the settings row), built for the host by
 * firmware/fuzz/build.py with -fsanitize=fuzzer,address,undefined.
 *
 * An input is what a host sends. Its first byte chooses how the rest is read:
 * - even: raw bytes, given to hal_usb_read as they are (the parser's resync and refusals);
 * - odd: records of [sel][len][len payload bytes], each packed here into a valid MAVLink 2
 *   frame of the message sel % NMSG of MSGIDS (so the fuzzer's payloads reach the handlers
 *   behind the CRC); sel >> 4 more passes of the main loop run after each record.
 * The main loop runs 1 ms of device time per pass while bytes wait, then 3 s more in 50 ms steps
 * (heartbeats, reports, a pending reboot's deadline). The stub HAL below has no sensors (every I2C address NACKs): the
 * sensor side is the emulator's tests' to check.
 */
#include <setjmp.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "hal.h"
#include "razor.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

/* ---- the stub board ----------------------------------------------------------------------- */

enum { USB_IN_MAX = 1 << 16 };

static struct {
    uint8_t in[USB_IN_MAX]; /* what the host has sent and the core has not read yet */
    size_t in_len, in_pos;
    uint32_t micros;
    uint8_t row[HAL_NVM_ROW_BYTES];
    uint8_t cause;
    jmp_buf reboot;
} stub;

int hal_i2c_start(uint8_t address, const uint8_t *tx, size_t tx_len, uint8_t *rx, size_t rx_len)
{
    (void)address, (void)tx, (void)tx_len, (void)rx, (void)rx_len;
    return HAL_I2C_BUSY;
}

int hal_i2c_poll(void) { return HAL_I2C_NACK_ADDRESS; }
void hal_i2c_abort(void) {}
int hal_i2c_recover(void) { return 1; }
uint32_t hal_micros(void) { return stub.micros; }

size_t hal_usb_read(uint8_t *buf, size_t cap)
{
    size_t n = stub.in_len - stub.in_pos;
    n = n < cap ? n : cap;
    memcpy(buf, &stub.in[stub.in_pos], n);
    stub.in_pos += n;
    return n;
}

/* The transmit side: room for any frame, and what is written is dropped. */
enum hal_usb_state hal_usb_state(void) { return HAL_USB_FREE; } /* a host that collects at once */
size_t hal_usb_send(const uint8_t *data, size_t len) { (void)data; return len; }

RAZOR_NORETURN void hal_reboot(void) { longjmp(stub.reboot, 1); }
void hal_serial_number(uint8_t out[16]) { memset(out, 0x5A, 16); }
uint8_t hal_reset_cause(void) { return stub.cause; }
void hal_watchdog_start(uint32_t timeout_ms) { (void)timeout_ms; }
void hal_watchdog_feed(void) {}
void hal_nvm_read(uint8_t row[HAL_NVM_ROW_BYTES]) { memcpy(row, stub.row, HAL_NVM_ROW_BYTES); }

int hal_nvm_write(const uint8_t row[HAL_NVM_ROW_BYTES])
{
    memcpy(stub.row, row, HAL_NVM_ROW_BYTES);
    return HAL_NVM_OK;
}

/* ---- the input ---------------------------------------------------------------------------- */

/* The messages razor.c handles, and two it ignores. */
static const uint32_t MSGIDS[] = {
    MAVLINK_MSG_ID_PARAM_SET,       MAVLINK_MSG_ID_PARAM_REQUEST_READ, MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
    MAVLINK_MSG_ID_COMMAND_LONG,    MAVLINK_MSG_ID_COMMAND_INT,        MAVLINK_MSG_ID_TIMESYNC,
    MAVLINK_MSG_ID_HEARTBEAT,       MAVLINK_MSG_ID_REQUEST_DATA_STREAM,
};
enum { NMSG = sizeof MSGIDS / sizeof MSGIDS[0] };

static void host_sends(const uint8_t *bytes, size_t len)
{
    const size_t room = USB_IN_MAX - stub.in_len;
    len = len < room ? len : room;
    memcpy(&stub.in[stub.in_len], bytes, len);
    stub.in_len += len;
}

static uint8_t host_seq;

/* One record as a frame from the host (system 255, component 190), packed with the library. */
static void host_sends_frame(uint32_t msgid, const uint8_t *payload, uint8_t len)
{
    const mavlink_msg_entry_t *e = mavlink_get_msg_entry(msgid);
    mavlink_message_t msg;
    memset(&msg, 0, sizeof msg);
    msg.msgid = msgid;
    memcpy(_MAV_PAYLOAD_NON_CONST(&msg), payload, len);
    mavlink_status_t st;
    memset(&st, 0, sizeof st);
    st.current_tx_seq = host_seq++;
    uint8_t max = e->max_msg_len;
    mavlink_finalize_message_buffer(&msg, 255, 190, &st, e->min_msg_len, len < max ? len : max, e->crc_extra);
    uint8_t frame[MAVLINK_MAX_PACKET_LEN];
    host_sends(frame, mavlink_msg_to_send_buffer(frame, &msg));
}

/* ---- the run ------------------------------------------------------------------------------ */

static struct razor fw;
static struct razor_retained kept;

/* Passes of the main loop, step_us apart; a reboot powers the core on again. */
static void run(int passes, uint32_t step_us)
{
    static volatile int left; /* kept across the longjmp */
    left = passes;
    while (left > 0) {
        if (setjmp(stub.reboot)) {
            stub.cause = HAL_RESET_SYSTEM;
            const struct razor_boot boot = {NULL, false, &kept};
            razor_init(&fw, &boot);
            continue;
        }
        while (left > 0) {
            left--;
            razor_poll(&fw);
            stub.micros += step_us;
        }
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    memset(&stub, 0, sizeof stub);
    memset(stub.row, 0xFF, sizeof stub.row);
    memset(&kept, 0, sizeof kept);
    stub.cause = HAL_RESET_POWER_ON;
    host_seq = 0;
    const struct razor_boot boot = {NULL, false, &kept};
    razor_init(&fw, &boot);
    run(5, 1000);
    if (size > 0 && (data[0] & 1u)) {
        size_t i = 1;
        while (i + 2 <= size) {
            const uint8_t sel = data[i], len = data[i + 1];
            i += 2;
            const uint8_t n = (uint8_t)(size - i < len ? size - i : len);
            host_sends_frame(MSGIDS[(sel & 0x0Fu) % NMSG], &data[i], n);
            i += n;
            run(1 + (sel >> 4), 1000);
        }
    } else if (size > 0) {
        host_sends(&data[1], size - 1);
    }
    while (stub.in_pos < stub.in_len) {
        run(1, 1000);
    }
    run(60, 50000);
    return 0;
}
