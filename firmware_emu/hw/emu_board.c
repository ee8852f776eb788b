/*
 * emu_board: the board layer of the emulator. It implements hal.h on the emulated hardware
 * (emu_hw.c) and runs the firmware core's main loop against it, event by event: the loop passes
 * when a sample reaches a chip, when the firmware says it has something to do by the clock
 * (razor_next_due: a driver's wait, a heartbeat), and when the host has sent bytes (each run
 * starts with a pass). A real board's loop spins; between these moments it would find nothing to
 * do. hal_reboot returns to the loop with longjmp, which then powers the core on again (the chips
 * keep their state, as a reset of the MCU alone leaves them). The MCU's watchdog (emu_hw.h) resets
 * it the same way when the firmware stops feeding it, and the reset faults (emu_board_set_resets)
 * make it hang, the MPU-9250 reset itself, or the supply brown out, at their times.
 *
 * The board layer is the Arduino sketch's (firmware/razor_m0) on the emulated hardware: an I2C
 * transfer runs on its own once started, as the sketch's SERCOM master runs it from its interrupt,
 * and its end (that interrupt) wakes the loop; a USB packet goes into the IN endpoint's bank only
 * when the bank is free, as the sketch's hal_usb_state lets it, so it never waits; and the
 * MPU-9250's INT line runs the firmware's data-ready handler (razor_data_ready) as the board's
 * NMI does. A pass takes the time its waits take (a bus recovery's clocks, a reboot's wait for the
 * bank); the chips sample and the bus runs meanwhile.
 *
 * The functions named emu_board_* are what firmware_emu/native.py calls through ctypes. Each
 * emulated board is its own struct; the hal.h calls find the board of the calling thread.
 */
#include <setjmp.h>
#include <string.h>

#include "emu_hw.h"
#include "emu_nvm.h"
#include "hal.h"
#include "razor.h"
#include "version.h"

#define EMU_TICK_US 1000000 /* the loop passes at least this often whatever the firmware says */
/* Before a pass the source has given the chips this far ahead: a pass may last a bus recovery or
 * a reboot's 20 ms wait for the USB bank, and the chips sample all along. */
#define EMU_HORIZON_NS 200000000
#define EMU_COUNTERS_MAX 64 /* the firmware's counters the board sums over its boots */
#define EMU_REBOOT_WAIT_NS 20000000 /* hal_reboot's delay for the last packet (the sketch's) */

/* The reset faults, each every so often in emulated time (0: never). */
struct emu_reset_faults {
    int64_t hang_every_us;       /* the main loop stops making progress: only the watchdog gets out */
    int64_t chip_reset_every_us; /* the MPU-9250 resets itself (emu_hw_mpu_power_on) */
    int64_t brownout_every_us;   /* the supply browns out: both chips and the MCU restart */
};

struct emu_reset_counts {
    uint32_t watchdog;  /* MCU resets by the watchdog */
    uint32_t brownout;
    uint32_t software;  /* hal_reboot */
    uint32_t hangs;     /* injected */
    uint32_t chip_resets;
    uint32_t brownouts;
};

/* A firmware the board runs: the core compiled for the host (below), or another CPU's image (the
 * ARM image under unicorn, firmware_emu/arm.py) whose calls through hal.h reach this board's
 * emulated hardware. pass() runs one pass of razor_poll and says whether it rebooted. */
struct emu_cpu {
    int32_t (*pass)(void *ctx);           /* 1: the firmware called hal_reboot */
    void (*power_on)(void *ctx);          /* razor_init after a reset */
    uint64_t (*next_due)(void *ctx);      /* razor_next_due, in the firmware's own clock */
    uint64_t (*clock)(void *ctx);         /* the firmware's 64-bit time (its clock's last reading) */
    uint32_t (*pending)(void *ctx);       /* samples in its transmit ring and its USB queue */
    uint32_t (*usb_queued)(void *ctx);    /* bytes in its USB queue, waiting for the bank */
    int32_t (*streaming)(void *ctx);
    size_t (*counters)(void *ctx, uint32_t *out, size_t cap); /* razor_counters */
    void (*irq)(void *ctx, int64_t at_ns); /* the INT line rose: its handler runs at at_ns */
    void *ctx;
};

struct emu_board {
    struct emu_hw hw;
    struct razor fw;
    float boot_params[RAZOR_PARAM_COUNT];
    struct razor_boot boot;
    jmp_buf reboot;
    struct emu_cpu cpu;
    int64_t next_pass; /* the next pass of the loop if no sample comes first */
    uint32_t reboots;
    uint32_t dropped_reboot; /* samples in the transmit ring when the MCU restarted */
    uint32_t irqs;           /* data-ready interrupts run */
    int32_t woken;           /* an interrupt ran since the loop was last scheduled */
    /* resets: what the firmware keeps across them, the faults that cause them */
    struct razor_retained retained; /* the host build's RAM that a reset leaves alone */
    struct emu_reset_faults faults;
    struct emu_reset_counts resets;
    int64_t next_fault[3];   /* the next hang, chip reset, brown-out (ns), INT64_MAX: none */
    int32_t hung;            /* the main loop spins without progress until the MCU resets */
    int32_t restarted;       /* the MCU reset since the run loop last handed over */
    uint64_t before[EMU_COUNTERS_MAX]; /* the firmware's counters summed over the boots before this one */
    struct emu_nvm nvm;      /* the settings row in flash */
    int32_t stalled;         /* the CPU waits for the flash (hal_nvm_write) */
};

_Static_assert(EMU_NVM_ROW == HAL_NVM_ROW_BYTES && EMU_NVM_PAGE == HAL_NVM_PAGE_BYTES, "the row of hal.h");

static _Thread_local struct emu_board *board;

/* ---- hal.h -------------------------------------------------------------------------------- */

int hal_i2c_start(uint8_t address, const uint8_t *tx, size_t tx_len, uint8_t *rx, size_t rx_len)
{
    return emu_hw_i2c_start(&board->hw, address, tx, tx_len, rx, rx_len);
}

int hal_i2c_poll(void)
{
    return emu_hw_i2c_poll(&board->hw);
}

void hal_i2c_abort(void)
{
    emu_hw_i2c_abort(&board->hw);
}

int hal_i2c_recover(void)
{
    return emu_hw_i2c_recover(&board->hw);
}

uint32_t hal_micros(void)
{
    return emu_hw_micros(&board->hw);
}

size_t hal_usb_read(uint8_t *buf, size_t cap)
{
    return emu_hw_usb_read(&board->hw, buf, cap);
}

int emu_board_usb_state(struct emu_board *b)
{
    return emu_hw_usb_state(&b->hw);
}

size_t emu_board_usb_send(struct emu_board *b, const uint8_t *data, size_t len)
{
    const int64_t sent = emu_hw_usb_send(&b->hw, data, len);
    return sent == (int64_t)len ? len : 0u;
}

enum hal_usb_state hal_usb_state(void)
{
    return (enum hal_usb_state)emu_board_usb_state(board);
}

size_t hal_usb_send(const uint8_t *data, size_t len)
{
    return emu_board_usb_send(board, data, len);
}

/* As the sketch's: the packet in the bank goes out first (its 20 ms delay). */
int64_t emu_board_reboot_wait(struct emu_board *b)
{
    return emu_hw_usb_drain(&b->hw, EMU_REBOOT_WAIT_NS);
}

RAZOR_NORETURN void hal_reboot(void)
{
    emu_board_reboot_wait(board);
    longjmp(board->reboot, 1);
}

void hal_serial_number(uint8_t out[16])
{
    memcpy(out, board->hw.opt.serial, 16);
}

uint8_t hal_reset_cause(void)
{
    return emu_hw_reset_cause(&board->hw);
}

void hal_watchdog_start(uint32_t timeout_ms)
{
    emu_hw_wdt_start(&board->hw, timeout_ms);
}

void hal_watchdog_feed(void)
{
    emu_hw_wdt_clear(&board->hw);
}

void hal_nvm_read(uint8_t row[HAL_NVM_ROW_BYTES])
{
    memcpy(row, board->nvm.row, HAL_NVM_ROW_BYTES);
}

int32_t emu_board_nvm_write(struct emu_board *b, const uint8_t *row);

int hal_nvm_write(const uint8_t row[HAL_NVM_ROW_BYTES])
{
    return emu_board_nvm_write(board, row);
}

/* ---- the board ---------------------------------------------------------------------------- */

enum emu_run_result {
    EMU_REACHED = 0, /* the clock reached `until` */
    EMU_NEED = 1,    /* the chips need samples the source has not given yet (*owed says which) */
    EMU_BACKLOG = 2, /* the transmit ring holds `backlog` samples, or the MCU restarted: let the host
                        read first (a restarted board's stream is off until the host asks again) */
};

/* The firmware's version as AUTOPILOT_VERSION's flight_sw_version carries it (without the type). */
uint32_t emu_board_firmware_version(void)
{
    return ((uint32_t)RAZOR_VERSION_MAJOR << 16) | ((uint32_t)RAZOR_VERSION_MINOR << 8) | RAZOR_VERSION_PATCH;
}

/* ---- the host build of the core as the board's CPU ----------------------------------------- */

static int32_t host_pass(void *ctx)
{
    struct emu_board *b = ctx;
    if (setjmp(b->reboot)) {
        return 1;
    }
    razor_poll(&b->fw);
    return 0;
}

static void host_power_on(void *ctx)
{
    struct emu_board *b = ctx;
    razor_init(&b->fw, &b->boot);
}

static uint64_t host_next_due(void *ctx)
{
    return razor_next_due(&((struct emu_board *)ctx)->fw);
}

static uint64_t host_clock(void *ctx)
{
    return ((struct emu_board *)ctx)->fw.clock.time;
}

static uint32_t host_pending(void *ctx)
{
    return razor_pending(&((struct emu_board *)ctx)->fw);
}

static uint32_t host_usb_queued(void *ctx)
{
    return razor_usb_queued(&((struct emu_board *)ctx)->fw);
}

static int32_t host_streaming(void *ctx)
{
    return razor_streaming(&((struct emu_board *)ctx)->fw);
}

static size_t host_counters(void *ctx, uint32_t *out, size_t cap)
{
    return razor_counters(&((struct emu_board *)ctx)->fw, out, cap);
}

/* The data-ready handler preempts whatever runs; micros() reads its own time meanwhile. */
static void host_irq(void *ctx, int64_t at_ns)
{
    struct emu_board *b = ctx;
    emu_hw_set_isr_time(&b->hw, at_ns);
    razor_data_ready(&b->fw);
    emu_hw_set_isr_time(&b->hw, -1);
}

/* The INT line, wired to the board's interrupt: the CPU's handler runs. */
static void board_irq(void *ctx, int64_t at_ns)
{
    struct emu_board *b = ctx;
    if (b->stalled) { /* the NMI runs when the flash is ready, its edge's time unknown: the sketch drops it */
        b->nvm.n.edges_unseen++;
        return;
    }
    b->irqs++;
    b->woken = 1;
    struct emu_board *caller = board;
    board = b;
    b->cpu.irq(b->cpu.ctx, at_ns);
    board = caller;
}

/* ---- the loop ------------------------------------------------------------------------------ */

/* The next pass: when the firmware is due, in emulated time (its clock counts from the boot). */
static void schedule(struct emu_board *b)
{
    if (b->hung) {
        b->next_pass = INT64_MAX; /* spinning: no pass of the loop until a reset */
        b->woken = 0;
        return;
    }
    const uint64_t due = b->cpu.next_due(b->cpu.ctx);
    /* the firmware's time now: its clock's last reading moved on by what micros() has counted since
     * (woken by an interrupt, the last reading is the last pass's) */
    const uint64_t last = b->cpu.clock(b->cpu.ctx);
    const uint64_t now = last + (uint32_t)(emu_hw_micros(&b->hw) - (uint32_t)last);
    const int64_t later = due > now ? (int64_t)(due - now) : 1; /* overdue: at once, but later */
    b->next_pass = b->hw.now + 1000 * (later < EMU_TICK_US ? later : EMU_TICK_US);
    int64_t wake = emu_hw_i2c_end(&b->hw); /* the SERCOM's interrupt at the transfer's STOP */
    if (b->cpu.usb_queued(b->cpu.ctx)) {
        /* more to send: the spinning loop puts the next packet in as soon as the bank is free */
        const int64_t free_at = emu_hw_usb_free_at(&b->hw);
        wake = free_at < wake ? free_at : wake;
    }
    if (wake < b->next_pass) {
        b->next_pass = wake > b->hw.now ? wake : b->hw.now + 1000;
    }
    b->woken = 0;
}

/* The MCU restarts (micros() from 0, RCAUSE `cause`), with the chips as they are; the firmware
 * powers on again, what its transmit ring held is lost. */
static void mcu_reset(struct emu_board *b, uint8_t cause)
{
    uint32_t counts[EMU_COUNTERS_MAX];
    const size_t n = b->cpu.counters(b->cpu.ctx, counts, EMU_COUNTERS_MAX);
    for (size_t i = 0; i < n; i++) {
        b->before[i] += counts[i];
    }
    b->reboots++;
    b->resets.watchdog += cause == HAL_RESET_WATCHDOG;
    b->resets.brownout += cause == HAL_RESET_BOD33;
    b->resets.software += cause == HAL_RESET_SYSTEM;
    b->dropped_reboot += b->cpu.pending(b->cpu.ctx);
    b->hung = 0;
    b->restarted = 1;
    emu_hw_mcu_reset(&b->hw, cause);
    b->cpu.power_on(b->cpu.ctx);
    b->next_pass = b->hw.now;
    b->woken = 0;
}

/* One pass of the loop; a reboot restarts the MCU. */
static void pass(struct emu_board *b)
{
    board = b;
    if (b->cpu.pass(b->cpu.ctx)) {
        mcu_reset(b, HAL_RESET_SYSTEM);
        return;
    }
    schedule(b);
}

/* The next reset fault or watchdog expiry (ns). */
static int64_t next_event(const struct emu_board *b)
{
    int64_t t = b->hw.wdt.deadline;
    for (int i = 0; i < 3; i++) {
        t = b->next_fault[i] < t ? b->next_fault[i] : t;
    }
    return t;
}

/* The faults and the watchdog at their times (a watchdog that expires during a pass resets the MCU
 * when the pass ends: passes last 70 ms at most, a USB write's timeout). */
static void events(struct emu_board *b)
{
    const int64_t now = b->hw.now;
    const int64_t every[3] = {b->faults.hang_every_us, b->faults.chip_reset_every_us, b->faults.brownout_every_us};
    for (int i = 0; i < 3; i++) {
        if (now < b->next_fault[i]) {
            continue;
        }
        b->next_fault[i] += every[i] * 1000;
        if (i == 0) {
            b->resets.hangs++;
            b->hung = 1;
            schedule(b);
        } else if (i == 1) {
            b->resets.chip_resets++;
            emu_hw_mpu_power_on(&b->hw);
        } else {
            b->resets.brownouts++;
            emu_hw_power_cycle(&b->hw);
            mcu_reset(b, HAL_RESET_BOD33);
        }
    }
    if (now >= b->hw.wdt.deadline) {
        mcu_reset(b, HAL_RESET_WATCHDOG);
    }
}

int32_t emu_board_run(struct emu_board *b, int64_t until_usec, int32_t backlog, int32_t *owed_out)
{
    const int64_t until = until_usec * 1000;
    board = b;
    *owed_out = emu_hw_owed(&b->hw, b->hw.now + EMU_HORIZON_NS);
    if (*owed_out) {
        return EMU_NEED;
    }
    if (!b->hung) {
        pass(b); /* what the host sent since the last call */
    }
    for (;;) {
        if (backlog > 0 && b->restarted) {
            b->restarted = 0;
            return EMU_BACKLOG;
        }
        /* the host should read first: samples back up, or its buffers fill (a hung CPU drains
         * nothing), and it has whole frames to take */
        if (backlog > 0 && ((!b->hung && b->cpu.pending(b->cpu.ctx) >= (uint32_t)backlog) ||
                            b->hw.host_held >= EMU_USB_HANDOVER) && emu_hw_usb_frames_ready(&b->hw)) {
            return EMU_BACKLOG;
        }
        *owed_out = emu_hw_owed(&b->hw, b->hw.now + EMU_HORIZON_NS);
        if (*owed_out) {
            return EMU_NEED;
        }
        if (b->next_pass <= b->hw.now) {
            pass(b); /* it takes its transfers' and waits' time */
            events(b);
            if (b->hw.now >= until) {
                return EMU_REACHED;
            }
            continue;
        }
        int64_t t = emu_hw_next_sample(&b->hw);
        t = t < b->next_pass ? t : b->next_pass;
        const int64_t event = next_event(b);
        t = t < event ? t : event;
        if (t >= until) {
            emu_hw_advance(&b->hw, until);
            events(b);
            if (b->woken) {
                schedule(b);
            }
            if (b->next_pass > until) {
                return EMU_REACHED;
            }
            continue;
        }
        emu_hw_advance(&b->hw, t); /* the chips take their samples; interrupts run */
        events(b);
        if (b->woken) {
            schedule(b); /* the handler may have made the firmware due */
        }
    }
}

/* Run another CPU's firmware on this board from now on (its first pass powers it on). */
void emu_board_set_cpu(struct emu_board *b, const struct emu_cpu *cpu)
{
    b->cpu = *cpu;
    board = b;
    emu_hw_set_irq(&b->hw, board_irq, b);
    b->cpu.power_on(b->cpu.ctx);
    b->next_pass = b->hw.now;
}

struct emu_hw *emu_board_hw(struct emu_board *b)
{
    return &b->hw;
}

size_t emu_board_size(void)
{
    return sizeof(struct emu_board);
}

void emu_board_init(struct emu_board *b, const struct emu_options *opt, const float *params, int32_t stream_on_boot)
{
    memset(b, 0, sizeof *b);
    emu_hw_init(&b->hw, opt);
    emu_nvm_init(&b->nvm, NULL);
    if (params) {
        memcpy(b->boot_params, params, sizeof b->boot_params);
        b->boot.params = b->boot_params;
    }
    b->boot.stream_on_boot = stream_on_boot != 0;
    b->boot.retained = &b->retained;
    for (int i = 0; i < 3; i++) {
        b->next_fault[i] = INT64_MAX;
    }
    const struct emu_cpu host = {host_pass,       host_power_on,  host_next_due, host_clock, host_pending,
                                 host_usb_queued, host_streaming, host_counters, host_irq,   b};
    emu_board_set_cpu(b, &host);
}

int64_t emu_board_now(const struct emu_board *b)
{
    return b->hw.now / 1000;
}

int64_t emu_board_now_ns(const struct emu_board *b)
{
    return b->hw.now;
}

size_t emu_board_push_imu(struct emu_board *b, const struct emu_imu_input *in, size_t n)
{
    return emu_hw_push_imu(&b->hw, in, n);
}

size_t emu_board_push_mag(struct emu_board *b, const struct emu_mag_input *in, size_t n)
{
    return emu_hw_push_mag(&b->hw, in, n);
}

void emu_board_config(const struct emu_board *b, struct emu_chip_config *out)
{
    *out = b->hw.config;
}

size_t emu_board_owed_times(const struct emu_board *b, int32_t which, size_t count, int64_t *out)
{
    return emu_hw_owed_times(&b->hw, which, count, out);
}

void emu_board_pause_source(struct emu_board *b, int32_t paused)
{
    b->hw.source_paused = paused;
}

size_t emu_board_usb_take(struct emu_board *b, uint8_t *out, size_t cap, uint32_t *ends, uint32_t *msgids,
                          uint8_t *cut, size_t max_frames, size_t *frames)
{
    return emu_hw_usb_take(&b->hw, out, cap, ends, msgids, cut, max_frames, frames);
}

void emu_board_usb_host_reading(struct emu_board *b, int32_t reading)
{
    emu_hw_usb_host_reading(&b->hw, reading);
}

size_t emu_board_usb_give(struct emu_board *b, const uint8_t *data, size_t len)
{
    return emu_hw_usb_give(&b->hw, data, len);
}

size_t emu_board_usb_collected(const struct emu_board *b)
{
    return (size_t)b->hw.host_held;
}

size_t emu_board_usb_held(const struct emu_board *b)
{
    return emu_hw_usb_held(&b->hw);
}

size_t emu_board_usb_held_frames(const struct emu_board *b, uint32_t msgid)
{
    return emu_hw_usb_held_frames(&b->hw, msgid);
}

void emu_board_set_connected(struct emu_board *b, int32_t connected)
{
    emu_hw_set_connected(&b->hw, connected);
}

size_t emu_board_counters(const struct emu_board *b, uint32_t *out, size_t cap)
{
    return b->cpu.counters(b->cpu.ctx, out, cap);
}

const char *emu_board_counter_name(size_t index)
{
    return razor_counter_name(index);
}

void emu_board_hw_counters(const struct emu_board *b, struct emu_hw_counters *out)
{
    *out = b->hw.n;
}

uint32_t emu_board_irqs(const struct emu_board *b)
{
    return b->irqs;
}

uint32_t emu_board_reboots(const struct emu_board *b)
{
    return b->reboots;
}

uint32_t emu_board_dropped_reboot(const struct emu_board *b)
{
    return b->dropped_reboot;
}

/* The reset faults from now on, each first at the next multiple of its period in emulated time;
 * ulp_ppm: the watchdog's clock against the crystal. */
void emu_board_set_resets(struct emu_board *b, const struct emu_reset_faults *faults, double ulp_ppm)
{
    b->faults = *faults;
    b->hw.wdt.ulp_ppm = ulp_ppm;
    const int64_t every[3] = {faults->hang_every_us, faults->chip_reset_every_us, faults->brownout_every_us};
    for (int i = 0; i < 3; i++) {
        const int64_t period = every[i] * 1000;
        b->next_fault[i] = period > 0 ? (b->hw.now / period + 1) * period : INT64_MAX;
    }
}

void emu_board_reset_counts(const struct emu_board *b, struct emu_reset_counts *out)
{
    *out = b->resets;
}

/* The firmware's counters summed over every boot of the board (those of a state, such as
 * samples_pending or reset_cause, are then sums too: read them from emu_board_counters). */
size_t emu_board_counter_totals(const struct emu_board *b, uint64_t *out, size_t cap)
{
    uint32_t counts[EMU_COUNTERS_MAX];
    const size_t n = b->cpu.counters(b->cpu.ctx, counts, EMU_COUNTERS_MAX);
    size_t k = 0;
    for (; k < n && k < cap; k++) {
        out[k] = b->before[k] + counts[k];
    }
    return k;
}

/* The watchdog as it is: running, its period in its own cycles, and when it will expire (ns). */
void emu_board_watchdog(const struct emu_board *b, struct emu_wdt *out)
{
    *out = b->hw.wdt;
}

int32_t emu_board_streaming(const struct emu_board *b)
{
    return b->cpu.streaming(b->cpu.ctx);
}

uint32_t emu_board_pending(const struct emu_board *b)
{
    return b->cpu.pending(b->cpu.ctx);
}

/* The chips take what is due by t, the firmware does not run (tests of the chip model). */
void emu_board_advance_chips(struct emu_board *b, int64_t t_usec)
{
    emu_hw_advance(&b->hw, t_usec * 1000);
}

uint8_t emu_board_peek(const struct emu_board *b, uint8_t address, uint8_t reg)
{
    return emu_hw_peek(&b->hw, address, reg);
}

/* A transfer on the emulated bus by someone other than the firmware (tests of the chip model). */
int32_t emu_board_i2c(struct emu_board *b, uint8_t address, const uint8_t *tx, size_t tx_len, uint8_t *rx,
                      size_t rx_len)
{
    return emu_hw_i2c(&b->hw, address, tx, tx_len, rx, rx_len);
}

/* ---- the settings row in flash (emu_nvm.h) ------------------------------------------------- */

/* hal_nvm_write on this board: the row erased and written while the CPU stalls, the chips sampling
 * and USB going on meanwhile (the firmware does it when the MPU-9250's FIFO has just been read). */
int32_t emu_board_nvm_write(struct emu_board *b, const uint8_t *row)
{
    const int64_t stall = emu_nvm_write(&b->nvm, row, b->hw.opt.ideal);
    b->stalled = 1;
    emu_hw_advance(&b->hw, b->hw.now + stall);
    b->stalled = 0;
    return HAL_NVM_OK;
}

void emu_board_nvm_row(const struct emu_board *b, uint8_t *out)
{
    memcpy(out, b->nvm.row, EMU_NVM_ROW);
}

/* The row as a board brings it along (a file kept across power cycles): in flash before the MCU
 * starts, so it is powered on again with it (before its first run). */
void emu_board_nvm_load(struct emu_board *b, const uint8_t *row)
{
    emu_nvm_init(&b->nvm, row);
    board = b;
    b->cpu.power_on(b->cpu.ctx);
}

void emu_board_nvm_counters(const struct emu_board *b, struct emu_nvm_counters *out)
{
    *out = b->nvm.n;
}
