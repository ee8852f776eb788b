/*
 * emu_hw: the Razor M0's hardware, emulated, behind hal.h: a register-level MPU-9250 and AK8963 on
 * an I2C bus (with injected faults), the MCU's 32-bit microsecond clock, the MPU-9250's INT line,
 * and the USB CDC port as the Arduino SAMD core drives it. The host build of the firmware core and
 * the ARM image under unicorn both run against it (through emu_board.c and firmware_emu/arm.py).
 *
 * Time is kept in nanoseconds of the MCU's crystal. Unless `ideal` is set, everything takes the
 * time the datasheets give it (ideal: no bus time, USB never waits, for tests that need it):
 * - I2C at 400 kHz (fast mode): one SCL period is 2.5 us; START, a repeated START and STOP one
 *   period each, every byte with its ACK nine, tBUF (1.3 us) of free bus after a STOP. A written
 *   byte takes effect at its ACK; a read byte is what the register holds as its first clock starts
 *   (so a FIFO that fills during a burst read gives its new bytes to the rest of the burst). The
 *   chips keep sampling through a transfer. A transfer runs on its own once started (the SERCOM
 *   master from its interrupt): its bytes happen as emulated time passes, whatever the CPU does.
 *   A stuck bus (i2c_stuck: a slave holds SDA low) stops the transfer under way for good and lets
 *   none start; the board layer's recovery (nine SCL clocks and a STOP, at 100 kHz) frees it once
 *   the window is over.
 * - The MPU-9250 samples on its own oscillator: `imu_ppm` against the MCU's crystal (the PLL's
 *   tolerance, PS-MPU-9250A-01 table 3.4: +-1 %); the AK8963 on its own (`mag_ppm`).
 * - INT: with INT_ENABLE RAW_RDY_EN each sample pulses the pin (50 us, LATCH_INT_EN 0); the board
 *   layer's edge interrupt (emu_hw_set_irq) runs `irq_latency` later, with some jitter.
 * - USB full speed, the CDC data IN endpoint's one bank (EPSTATUS.BK1RDY): a packet of at most 63
 *   bytes (what the SparkFun SAMD core's USBDeviceClass::send puts in it at once when it is free)
 *   stays in the bank until the host collects it (at most EMU_USB_PACKETS_PER_FRAME packets in
 *   each 1 ms frame, each taking its bus time), and only then may the next go in; a send while it
 *   is full is the board layer's error (counted and refused: on the board, the core would wait).
 *   The host collects while its driver has room: a host program that reads keeps it drained; one
 *   that opened the port and reads nothing leaves EMU_USB_THROTTLE bytes before its tty throttles
 *   the port (emu_hw_usb_host_reading). An MCU reset or an unplug resets the USB device: the
 *   packet in the bank never reaches the host, and the device sees NO_HOST at least once.
 *
 * What the chips do, from their datasheets (register map sections in mpu9250_regs.h):
 * - MPU-9250: reset values (every register 0x00 but PWR_MGMT_1 0x01 and WHO_AM_I 0x71); H_RESET,
 *   FIFO_RST and SIG_COND_RST self-clearing; the output rate from DLPF_CFG, FCHOICE_B and
 *   SMPLRT_DIV (the divider only for DLPF_CFG 1-6); quantisation and saturation at GYRO_FS_SEL and
 *   ACCEL_FS_SEL; data registers big-endian; a 512-byte FIFO filled in register order with what
 *   the FIFO_EN register selects, FIFO_MODE 1 refusing bytes when full and 0 overwriting the
 *   oldest, either setting INT_STATUS FIFO_OFLOW_INT; FIFO_COUNTH latching both count bytes;
 *   FIFO_R_W read when empty giving the last byte read; a FIFO_RST while the FIFO_EN register still
 *   lets the chip write counted as a violation (the reset is asynchronous to the sample clock, and
 *   drivers stop the writes first); INT_STATUS cleared by reading it; reading FIFO_R_W pops the
 *   FIFO without moving the register pointer; auto-increment elsewhere; the AK8963 reachable only
 *   with INT_PIN_CFG BYPASS_EN set and USER_CTRL I2C_MST_EN clear.
 * - AK8963: WIA 0x48; continuous modes at 8 and 100 Hz from the moment the mode is set; 14 or 16
 *   bit output (ST2 BITM mirrors CNTL1 BIT); readings saturated at +-8190 / +-32760 and, like the
 *   real sensor, not yet corrected by its fuse-ROM sensitivity (ASA, readable in fuse ROM mode
 *   only); DRDY set by a measurement, DOR when it overwrites one not read, both cleared by reading
 *   a data register or ST2; HOFL when |X| + |Y| + |Z| >= 4912 uT; a mode change that skips
 *   power-down counted as a violation.
 * Sample values come from outside (the sensor model or a replay) as physical quantities in each
 * chip's own axes, at the times the chip's configuration and oscillator imply (emu_hw_owed_times).
 */
#ifndef EMU_HW_H
#define EMU_HW_H

#include <stddef.h>
#include <stdint.h>

#define EMU_IMU_QUEUE 4096      /* samples given ahead of time */
#define EMU_MAG_QUEUE 1024
#define EMU_USB_TX 131072       /* bytes sent by the firmware that the host side has not taken */
#define EMU_USB_TX_FRAMES 8192  /* frames among them */
#define EMU_USB_RX 4096

#define EMU_I2C_BIT_NS 2500             /* SCL at 400 kHz */
#define EMU_I2C_BUF_NS 1300             /* tBUF: bus free between a STOP and a START */
#define EMU_I2C_RECOVER_BIT_NS 10000    /* the board layer's recovery clocks SCL at 100 kHz */
#define EMU_I2C_TX_MAX 8                /* bytes a transfer may write */
#define EMU_IRQ_LATENCY_NS 2000         /* EIC synchroniser, NMI entry, the handler's micros() */
#define EMU_IRQ_JITTER_NS 3000          /* ... and up to this much more */
#define EMU_USB_PACKET 64               /* the bulk endpoint's size (EPX_SIZE) */
#define EMU_USB_CHUNK 63                /* the SparkFun SAMD core sends EPX_SIZE - 1 bytes a packet */
#define EMU_USB_PACKETS_PER_FRAME 19    /* full-speed bulk: at most 19 64-byte packets a 1 ms frame */
#define EMU_USB_FRAME_NS 1000000
#define EMU_USB_BIT_NS 83               /* 12 Mbit/s */
#define EMU_USB_PACKET_OVERHEAD 16      /* token, sync, PID, CRC, handshake, gaps: bytes' worth */
#define EMU_USB_HOST_BYTES 65536        /* the host's CDC-ACM and tty buffers while its program reads */
#define EMU_USB_THROTTLE 4096           /* ... and what they take before throttling when it does not */
#define EMU_USB_HANDOVER 16384          /* a run hands over to the host side when it holds this much */

/* One MPU-9250 sample: MPU-9250 axes, SI units (m/s^2, rad/s, degC), before the ADC. */
struct emu_imu_input {
    int64_t time_ns;
    double accel[3];
    double gyro[3];
    double temp_c;
};

/* One AK8963 measurement: AK8963 axes, microtesla. overflow != 0 forces ST2 HOFL. */
struct emu_mag_input {
    int64_t time_ns;
    double field_ut[3];
    int32_t overflow;
};

enum emu_chip_fault {
    EMU_CHIP_OK = 0,
    EMU_CHIP_ABSENT = 1,   /* no ACK at its address */
    EMU_CHIP_WRONG_ID = 2, /* answers, with another WHO_AM_I / WIA */
};

struct emu_options {
    int64_t start_usec;   /* time at power-on; micros() reads it then */
    uint8_t serial[16];   /* the SAMD21's serial number words */
    uint8_t asa[3];       /* the AK8963's fuse-ROM sensitivity adjustment */
    int32_t imu_fault;    /* enum emu_chip_fault */
    int32_t mag_fault;
    double i2c_error_rate; /* probability that a transfer fails */
    double mag_overflow_rate; /* probability that a measurement overflows (ST2 HOFL): a magnet near */
    uint64_t seed;
    double imu_ppm;       /* the MPU-9250's sample clock against the MCU's crystal (+: fast) */
    double mag_ppm;       /* the AK8963's */
    int32_t ideal;        /* 1: the bus and USB take no time */
    int64_t i2c_stuck_period_ns; /* every this long a slave holds SDA low (0: never) ... */
    int64_t i2c_stuck_ns;        /* ... and clocking SCL frees it only after this long */
};

/* What the chips' registers make of the samples, for the sample source. */
struct emu_chip_config {
    uint32_t epoch;         /* changes whenever anything below changes */
    int32_t imu_sampling;   /* 0 while asleep */
    int32_t fifo_enabled;   /* the FIFO_EN register selects sensor data */
    double imu_period_ns;   /* samples at imu_t0 + k * period, k >= 1, on the chip's own clock */
    int64_t imu_t0_ns;
    double gyro_scale;      /* rad/s per LSB */
    double accel_scale;     /* m/s^2 per LSB */
    double gyro_dlpf_hz;
    double accel_dlpf_hz;
    int32_t mag_measuring;  /* continuous mode */
    int32_t mag_bits;
    double mag_period_ns;   /* measurements at mag_t0 + k * period, k >= 1 */
    int64_t mag_t0_ns;
    uint32_t imu_nominal_us; /* the period the registers ask for */
    uint32_t mag_nominal_us;
};

struct emu_hw_counters {
    uint64_t i2c_transfers;
    uint64_t i2c_bytes;          /* on the bus: address bytes (one more for a repeated start) and data */
    uint64_t i2c_errors;         /* injected */
    uint64_t i2c_busy_ns;        /* time the bus was held */
    uint64_t imu_samples;        /* taken by the MPU-9250 */
    uint64_t fifo_bytes_lost;    /* refused or overwritten in a full FIFO */
    uint64_t fifo_empty_reads;   /* FIFO_R_W read with nothing in the FIFO */
    uint64_t fifo_reset_violations; /* FIFO_RST written while the FIFO_EN register let the chip write */
    uint64_t int_pulses;         /* data-ready pulses on the INT pin */
    uint64_t mag_samples;
    uint64_t mag_overruns;       /* DOR set */
    uint64_t mag_overflows;      /* HOFL set */
    uint64_t ak_mode_violations; /* a mode change without power-down in between */
    uint64_t source_underruns;   /* a sample due that the source had not given (a bug) */
    uint64_t usb_tx_bytes;
    uint64_t usb_rx_bytes;
    uint64_t usb_packets;        /* collected by the host */
    uint64_t usb_refused_sends;  /* sends while the bank was full or no host there: a board-layer bug */
    uint64_t usb_lost_packets;   /* packets in the bank when the USB device was reset */
    uint64_t usb_cut_frames;     /* frames such a reset cut (a part of them never reached the host) */
    uint64_t i2c_stuck;          /* times the bus stuck (injected) */
    uint64_t i2c_aborts;         /* transfers the master gave up */
    uint64_t i2c_recoveries;     /* recoveries clocked (nine clocks and a STOP each) */
    uint64_t i2c_stuck_ns_max;   /* the longest the bus stayed stuck, from sticking to freed */
};

/* The I2C transfer under way: its bytes, each at its own time. */
enum emu_i2c_phase {
    EMU_I2C_ADDRESS, /* START, the address and its ACK end at `at` */
    EMU_I2C_WRITE,   /* tx[index] takes effect at its ACK, at `at` */
    EMU_I2C_READ,    /* rx[index] is read as its first clock starts, at `at` */
    EMU_I2C_STOP,    /* the STOP ends at `at` */
};

struct emu_i2c {
    int32_t active;
    int32_t result; /* HAL_I2C_BUSY while under way, then how it ended */
    int32_t mpu;    /* who answers at the address */
    int32_t ak;
    uint8_t tx[EMU_I2C_TX_MAX];
    size_t tx_len;
    uint8_t *rx;    /* the caller's buffer */
    size_t rx_len;
    size_t stop;    /* the byte an injected fault breaks it off at (beyond the last: none) */
    size_t done;    /* bytes transferred, the address the first */
    size_t index;   /* within tx or rx */
    int32_t phase;  /* enum emu_i2c_phase */
    int64_t began;
    int64_t at;     /* the next event */
    int64_t end;    /* its STOP's end */
};

/* One frame the firmware sent, until the host side takes it. */
struct emu_usb_frame {
    uint64_t end;    /* absolute offset of its end in what the firmware sent */
    uint32_t msgid;  /* MAVLink 2 message id, or UINT32_MAX (garbage) */
    uint8_t cut;     /* a reset of the USB device kept a part of it from the host */
};

/* The frame being delineated in what the firmware sends (packets run across frames). */
struct emu_usb_parse {
    uint8_t header[10];
    uint32_t got;    /* header bytes so far */
    uint32_t left;   /* bytes of it still to come after the header */
    uint32_t msgid;
};

/* The MCU's watchdog (SAMD21 datasheet 18, WDT): clocked by GCLK_WDT, the ultra-low-power RC
 * oscillator OSCULP32K divided by 32 (1.024 kHz nominal), which runs `ulp_ppm` off the crystal
 * (datasheet 37.13.5: 31.293 to 34.570 kHz at 25 C and 3.3 V, -4.5 % to +5.5 %; 25.559 to 38.011
 * kHz over -40 to 85 C, -22 % to +16 %). CONFIG.PER gives the period, 8 << PER cycles (PER 0 to
 * 11); a write of 0xA5 to CLEAR starts the count again (the write's synchronisation, 2-3 cycles of
 * GCLK_WDT, is not modelled: the board layer never waits for it); when the count reaches the
 * period the WDT resets the MCU (RCAUSE WDT) and its registers return to their reset values: off. */
#define EMU_WDT_HZ 1024.0
#define EMU_WDT_PER_MAX 11

struct emu_wdt {
    int32_t running;
    uint32_t cycles;    /* the period in WDT clock cycles: 8 << PER */
    int64_t deadline;   /* when the count reaches the period (ns), INT64_MAX while off */
    double ulp_ppm;     /* OSCULP32K against the MCU's crystal (+: fast, a shorter timeout) */
    uint64_t clears;    /* CLEAR writes */
    uint64_t starts;
};

struct emu_hw;
typedef void (*emu_irq_fn)(void *ctx, int64_t at_ns);

struct emu_hw {
    int64_t now;      /* nanoseconds of emulated time */
    int64_t boot_at;  /* micros() = (now - boot_at) / 1000, modulo 2^32 */
    int64_t isr_at;   /* >= 0 while an interrupt handler runs: its own time */
    struct emu_options opt;
    uint64_t rng;
    emu_irq_fn irq;
    void *irq_ctx;
    /* MPU-9250 */
    uint8_t mpu[128];
    uint8_t mpu_ptr;
    uint8_t fifo[512];
    uint16_t fifo_head;
    uint16_t fifo_count;
    uint8_t fifo_last;     /* the last byte read from the FIFO */
    uint8_t count_latch;   /* FIFO_COUNTL as latched by reading FIFO_COUNTH */
    struct emu_imu_input imu_q[EMU_IMU_QUEUE];
    uint16_t imu_head;
    uint16_t imu_count;
    int64_t imu_next_k;    /* the grid index of the next sample the source owes */
    int32_t source_paused; /* the source has nothing to give (a replay waiting, or over) */
    int64_t config_at;     /* when the configuration last changed */
    /* AK8963 */
    uint8_t ak[0x13];
    uint8_t ak_ptr;
    struct emu_mag_input mag_q[EMU_MAG_QUEUE];
    uint16_t mag_head;
    uint16_t mag_count;
    int64_t mag_next_k;
    struct emu_chip_config config;
    int64_t bus_free;      /* when the I2C bus may start again */
    struct emu_i2c xfer;   /* the transfer under way, if any */
    int32_t bus_stuck;     /* a slave holds SDA low */
    int64_t stuck_until;   /* clocking SCL frees it from then */
    int64_t stuck_windows; /* i2c_stuck windows begun */
    /* USB: the device side (what the firmware wrote), the endpoint, the host side */
    int32_t usb_connected;
    int32_t host_reading;
    uint8_t tx[EMU_USB_TX];
    uint64_t tx_written;   /* bytes written since start (absolute) */
    uint64_t tx_taken;     /* bytes the host side has taken (absolute) */
    struct emu_usb_frame frames[EMU_USB_TX_FRAMES];
    uint32_t frames_head;
    uint32_t frames_count;
    struct emu_usb_parse parse;
    int32_t usb_reset_unseen; /* unplugged since the firmware last saw NO_HOST */
    uint64_t resolved;     /* bytes collected by the host or lost, from the start (absolute) */
    uint64_t host_held;    /* collected, not taken: in the host's buffers */
    int32_t ep_busy;       /* a packet is in the IN bank, not collected */
    uint32_t ep_len;       /* its length (0: a zero-length packet) */
    int64_t ep_ready;      /* when it was made ready */
    int64_t usb_bus_free;  /* the end of the last packet's transfer */
    int64_t usb_frame;     /* the 1 ms frame the count below is for */
    uint32_t usb_frame_packets;
    uint8_t rx[EMU_USB_RX];
    uint32_t rx_head;
    uint32_t rx_len;
    struct emu_hw_counters n;
    /* the MCU's watchdog and reset controller */
    struct emu_wdt wdt;
    uint8_t rcause;        /* PM RCAUSE as the firmware reads it at boot (enum hal_reset_cause) */
};

void emu_hw_init(struct emu_hw *hw, const struct emu_options *opt);

/* The board layer's interrupt handler for the MPU-9250's INT line (NULL: none attached). */
void emu_hw_set_irq(struct emu_hw *hw, emu_irq_fn fn, void *ctx);
/* While an interrupt handler runs, micros() reads its own time (at_ns), else -1. */
void emu_hw_set_isr_time(struct emu_hw *hw, int64_t at_ns);

/* hal.h, served: a transfer started, its state (HAL_I2C_BUSY, then its result), given up; a stuck
 * bus clocked free (nine clocks and a STOP; nonzero when it is idle after) */
int emu_hw_i2c_start(struct emu_hw *hw, uint8_t address, const uint8_t *tx, size_t tx_len, uint8_t *rx,
                     size_t rx_len);
int emu_hw_i2c_poll(const struct emu_hw *hw);
void emu_hw_i2c_abort(struct emu_hw *hw);
int emu_hw_i2c_recover(struct emu_hw *hw);
/* When the transfer under way ends (its STOP: the SERCOM's interrupt), or INT64_MAX. */
int64_t emu_hw_i2c_end(const struct emu_hw *hw);
/* A whole transfer, the caller waiting for it (tests of the chip model; a stuck bus: given up). */
int emu_hw_i2c(struct emu_hw *hw, uint8_t address, const uint8_t *tx, size_t tx_len, uint8_t *rx, size_t rx_len);
uint32_t emu_hw_micros(const struct emu_hw *hw);
size_t emu_hw_usb_read(struct emu_hw *hw, uint8_t *buf, size_t cap);
/* hal_usb_state: the bank's state (enum hal_usb_state), HAL_USB_NO_HOST once after an unplug. */
int emu_hw_usb_state(struct emu_hw *hw);
/* hal_usb_send: a packet into the free bank (len, at most EMU_USB_CHUNK), or -1 (refused). */
int64_t emu_hw_usb_send(struct emu_hw *hw, const uint8_t *data, size_t len);
/* Let time pass until the host has collected the bank's packet, timeout_ns at most (what the
 * board layer's reboot waits); returns the time waited. */
int64_t emu_hw_usb_drain(struct emu_hw *hw, int64_t timeout_ns);

/* the sample source's side */
size_t emu_hw_push_imu(struct emu_hw *hw, const struct emu_imu_input *in, size_t n);
size_t emu_hw_push_mag(struct emu_hw *hw, const struct emu_mag_input *in, size_t n);
/* The next `count` times (ns) of a chip's grid that the source owes (which: 1 IMU, 2 AK8963). */
size_t emu_hw_owed_times(const struct emu_hw *hw, int which, size_t count, int64_t *out);
/* Which chips need samples the source has not given, up to time `until` (1 IMU, 2 AK8963). */
int emu_hw_owed(const struct emu_hw *hw, int64_t until);
/* The time of the next sample a chip takes, or INT64_MAX. */
int64_t emu_hw_next_sample(const struct emu_hw *hw);
/* Move the clock to t (>= now) and let the chips take what is due by then. */
void emu_hw_advance(struct emu_hw *hw, int64_t t);

/* the host side of the USB cable: whole frames out, with their ends, message ids and whether a
 * reset of the USB device cut them; bytes in */
size_t emu_hw_usb_take(struct emu_hw *hw, uint8_t *out, size_t cap, uint32_t *ends, uint32_t *msgids,
                       uint8_t *cut, size_t max_frames, size_t *frames);
size_t emu_hw_usb_give(struct emu_hw *hw, const uint8_t *data, size_t len);
/* Whether the host program reads (its buffers drain) or not (they throttle at EMU_USB_THROTTLE). */
void emu_hw_usb_host_reading(struct emu_hw *hw, int reading);
/* When the host collects the packet in the bank (INT64_MAX: none there, or its buffers full). */
int64_t emu_hw_usb_free_at(struct emu_hw *hw);
/* Whether the host side has a whole frame to take. */
int emu_hw_usb_frames_ready(struct emu_hw *hw);
/* Frames with this MAVLink 2 message id among those the USB side holds. */
size_t emu_hw_usb_held_frames(const struct emu_hw *hw, uint32_t msgid);
/* Bytes the firmware wrote that the host side has not taken. */
size_t emu_hw_usb_held(const struct emu_hw *hw);
/* Plug or unplug the cable. Unplugging resets the USB device (the bank's packet is lost, the
 * frames it cuts marked) and leaves every frame the USB side holds for the host side to take and
 * count as lost with the cable. */
void emu_hw_set_connected(struct emu_hw *hw, int connected);

/* the watchdog and the reset controller: hal.h, served */
void emu_hw_wdt_start(struct emu_hw *hw, uint32_t timeout_ms);
void emu_hw_wdt_clear(struct emu_hw *hw);
uint8_t emu_hw_reset_cause(const struct emu_hw *hw);
/* The MCU restarts with this RCAUSE: micros() from 0, the WDT off; the chips as they are. */
void emu_hw_mcu_reset(struct emu_hw *hw, uint8_t cause);
/* The MPU-9250 resets itself (a glitch on its supply): every register to its power-on value, the
 * FIFO emptied (register map 4.1: PWR_MGMT_1 0x01, WHO_AM_I 0x71, every other 0x00). */
void emu_hw_mpu_power_on(struct emu_hw *hw);
/* A brown-out: both chips start from power-on, the MCU resets with RCAUSE BOD33. */
void emu_hw_power_cycle(struct emu_hw *hw);

/* A register as it is, without the side effects of reading it (for tests). */
uint8_t emu_hw_peek(const struct emu_hw *hw, uint8_t address, uint8_t reg);

#endif /* EMU_HW_H */
