"""The firmware core compiled for the host, on the emulated hardware, loaded with ctypes.

``pip install -e .`` builds two libraries from firmware/core and firmware_emu/hw (setup.py): the
firmware, and its naive build option (time_usec the 32-bit micros()). ``NativeBoard`` is one
emulated board: the chips' register model fed with samples, the MCU clock, the USB bytes, and the
firmware's main loop run against them event by event (``run``). ctypes releases the GIL while the
C code runs, so calls into one board must not overlap (the firmware's hal.h finds its board
through a thread-local pointer that each call sets); boards in different threads run in parallel.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
from dataclasses import dataclass

import numpy as np

from protocol import RazorError, firmware_tables, params as param_table

# struct emu_imu_input / emu_mag_input (emu_hw.h), as numpy records
IMU_INPUT = np.dtype([("time_ns", "<i8"), ("accel", "<f8", 3), ("gyro", "<f8", 3), ("temp_c", "<f8")])
MAG_INPUT = np.dtype([("time_ns", "<i8"), ("field_ut", "<f8", 3), ("overflow", "<i4"), ("_pad", "<i4")])

REACHED, NEED, BACKLOG = 0, 1, 2  # enum emu_run_result
OWED_IMU, OWED_MAG = 1, 2
CHIP_OK, CHIP_ABSENT, CHIP_WRONG_ID = 0, 1, 2  # enum emu_chip_fault
MPU9250_ADDRESS = 0x68
AK8963_ADDRESS = 0x0C
TAKE_BYTES = 65536
TAKE_FRAMES = 4096
# The MPU-9250's sample clock against the MCU's crystal when nothing says otherwise: a board's
# chip is never exactly on (PLL tolerance +-1 %, PS-MPU-9250A-01 table 3.4); and the AK8963's.
DEFAULT_CHIP_PPM = -1800.0
DEFAULT_MAG_PPM = 900.0
EMU_IRQ_LATENCY_US, EMU_IRQ_JITTER_US = 2.0, 3.0  # emu_hw.h: EMU_IRQ_LATENCY_NS, EMU_IRQ_JITTER_NS


class _Options(ctypes.Structure):
    _fields_ = [("start_usec", ctypes.c_int64), ("serial", ctypes.c_uint8 * 16),
                ("asa", ctypes.c_uint8 * 3), ("imu_fault", ctypes.c_int32),
                ("mag_fault", ctypes.c_int32), ("i2c_error_rate", ctypes.c_double),
                ("mag_overflow_rate", ctypes.c_double), ("seed", ctypes.c_uint64),
                ("imu_ppm", ctypes.c_double), ("mag_ppm", ctypes.c_double), ("ideal", ctypes.c_int32),
                ("i2c_stuck_period_ns", ctypes.c_int64), ("i2c_stuck_ns", ctypes.c_int64)]


class _ChipConfig(ctypes.Structure):
    _fields_ = [("epoch", ctypes.c_uint32), ("imu_sampling", ctypes.c_int32),
                ("fifo_enabled", ctypes.c_int32),
                ("imu_period_ns", ctypes.c_double), ("imu_t0_ns", ctypes.c_int64),
                ("gyro_scale", ctypes.c_double), ("accel_scale", ctypes.c_double),
                ("gyro_dlpf_hz", ctypes.c_double), ("accel_dlpf_hz", ctypes.c_double),
                ("mag_measuring", ctypes.c_int32), ("mag_bits", ctypes.c_int32),
                ("mag_period_ns", ctypes.c_double), ("mag_t0_ns", ctypes.c_int64),
                ("imu_nominal_us", ctypes.c_uint32), ("mag_nominal_us", ctypes.c_uint32)]


_HW_COUNTERS = ("i2c_transfers", "i2c_bytes", "i2c_errors", "i2c_busy_ns", "imu_samples", "fifo_bytes_lost",
                "fifo_empty_reads", "fifo_reset_violations", "int_pulses", "mag_samples", "mag_overruns",
                "mag_overflows", "ak_mode_violations", "source_underruns", "usb_tx_bytes", "usb_rx_bytes",
                "usb_packets", "usb_refused_sends", "usb_lost_packets", "usb_cut_frames",
                "i2c_stuck", "i2c_aborts", "i2c_recoveries", "i2c_stuck_ns_max")


class _HwCounters(ctypes.Structure):
    _fields_ = [(name, ctypes.c_uint64) for name in _HW_COUNTERS]


# the reset faults and what they did (emu_board.c), the watchdog (emu_hw.h struct emu_wdt)
class _ResetFaults(ctypes.Structure):
    _fields_ = [("hang_every_us", ctypes.c_int64), ("chip_reset_every_us", ctypes.c_int64),
                ("brownout_every_us", ctypes.c_int64)]


_RESET_COUNTS = ("watchdog", "brownout", "software", "hangs", "chip_resets", "brownouts")


class _ResetCounts(ctypes.Structure):
    _fields_ = [(name, ctypes.c_uint32) for name in _RESET_COUNTS]


class _Wdt(ctypes.Structure):
    _fields_ = [("running", ctypes.c_int32), ("cycles", ctypes.c_uint32), ("deadline", ctypes.c_int64),
                ("ulp_ppm", ctypes.c_double), ("clears", ctypes.c_uint64), ("starts", ctypes.c_uint64)]


# The watchdog's clock (OSCULP32K / 32) against the crystal when nothing says otherwise: the slow end
# of its band at 25 C and 3.3 V (31.293 kHz, SAMD21 datasheet 37.13.5), so the longest timeout.
DEFAULT_ULP_PPM = -45_000.0


NVM_ROW_BYTES = 256  # emu_nvm.h EMU_NVM_ROW, hal.h HAL_NVM_ROW_BYTES
_NVM_COUNTERS = ("erases", "pages", "stall_ns", "edges_unseen")  # struct emu_nvm_counters


class _NvmCounters(ctypes.Structure):
    _fields_ = [(name, ctypes.c_uint64) for name in _NVM_COUNTERS]


# struct emu_cpu (emu_board.c): the firmware a board runs, as C callbacks
_PASS = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p)
_POWER_ON = ctypes.CFUNCTYPE(None, ctypes.c_void_p)
_U64 = ctypes.CFUNCTYPE(ctypes.c_uint64, ctypes.c_void_p)
_U32 = ctypes.CFUNCTYPE(ctypes.c_uint32, ctypes.c_void_p)
_I32 = ctypes.CFUNCTYPE(ctypes.c_int32, ctypes.c_void_p)
_COUNTERS = ctypes.CFUNCTYPE(ctypes.c_size_t, ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint32), ctypes.c_size_t)
_IRQ = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_int64)


class _Cpu(ctypes.Structure):
    _fields_ = [("one_pass", _PASS), ("power_on", _POWER_ON), ("next_due", _U64), ("clock", _U64),
                ("pending", _U32), ("usb_queued", _U32), ("streaming", _I32), ("counters", _COUNTERS), ("irq", _IRQ),
                ("ctx", ctypes.c_void_p)]


@dataclass(frozen=True)
class ChipConfig:
    """What the emulated chips' registers say, for the sample source (SI units). The periods are
    the chips' own (their oscillators against the MCU's crystal), in microseconds of the MCU."""

    epoch: int
    imu_sampling: bool
    fifo_enabled: bool
    imu_period_usec: float
    imu_t0_usec: float
    gyro_scale: float
    accel_scale: float
    gyro_dlpf_hz: float
    accel_dlpf_hz: float
    mag_measuring: bool
    mag_period_usec: float
    mag_t0_usec: float
    mag_bits: int
    imu_nominal_usec: int  # the period the registers ask for

    @property
    def odr_hz(self) -> float:
        return 1e6 / self.imu_period_usec


_LIBRARIES: dict[bool, ctypes.CDLL] = {}
P = ctypes.c_void_p
SIZE = ctypes.c_size_t
_SIGNATURES = {
    "emu_board_size": ([], SIZE),
    "emu_board_init": ([P, ctypes.POINTER(_Options), P, ctypes.c_int32], None),
    "emu_board_run": ([P, ctypes.c_int64, ctypes.c_int32, ctypes.POINTER(ctypes.c_int32)], ctypes.c_int32),
    "emu_board_now": ([P], ctypes.c_int64),
    "emu_board_push_imu": ([P, P, SIZE], SIZE),
    "emu_board_push_mag": ([P, P, SIZE], SIZE),
    "emu_board_config": ([P, ctypes.POINTER(_ChipConfig)], None),
    "emu_board_now_ns": ([P], ctypes.c_int64),
    "emu_board_owed_times": ([P, ctypes.c_int32, SIZE, P], SIZE),
    "emu_board_pause_source": ([P, ctypes.c_int32], None),
    "emu_board_usb_take": ([P, P, SIZE, P, P, P, SIZE, ctypes.POINTER(SIZE)], SIZE),
    "emu_board_usb_host_reading": ([P, ctypes.c_int32], None),
    "emu_board_usb_give": ([P, ctypes.c_char_p, SIZE], SIZE),
    "emu_board_usb_held": ([P], SIZE),
    "emu_board_usb_collected": ([P], SIZE),
    "emu_board_usb_held_frames": ([P, ctypes.c_uint32], SIZE),
    "emu_board_set_connected": ([P, ctypes.c_int32], None),
    "emu_board_firmware_version": ([], ctypes.c_uint32),
    "emu_board_counters": ([P, P, SIZE], SIZE),
    "emu_board_counter_name": ([SIZE], ctypes.c_char_p),
    "emu_board_hw_counters": ([P, ctypes.POINTER(_HwCounters)], None),
    "emu_board_reboots": ([P], ctypes.c_uint32),
    "emu_board_irqs": ([P], ctypes.c_uint32),
    "emu_board_dropped_reboot": ([P], ctypes.c_uint32),
    "emu_board_streaming": ([P], ctypes.c_int32),
    "emu_board_pending": ([P], ctypes.c_uint32),
    "emu_board_peek": ([P, ctypes.c_uint8, ctypes.c_uint8], ctypes.c_uint8),
    "emu_board_advance_chips": ([P, ctypes.c_int64], None),
    "emu_board_i2c": ([P, ctypes.c_uint8, ctypes.c_char_p, SIZE, P, SIZE], ctypes.c_int32),
    "emu_board_set_cpu": ([P, ctypes.POINTER(_Cpu)], None),
    "emu_board_hw": ([P], P),
    # the board layer's hal.h, for a CPU that is not the host build (the ARM image)
    "emu_hw_i2c_start": ([P, ctypes.c_uint8, ctypes.c_char_p, SIZE, P, SIZE], ctypes.c_int),
    "emu_hw_i2c_poll": ([P], ctypes.c_int),
    "emu_hw_i2c_abort": ([P], None),
    "emu_hw_i2c_recover": ([P], ctypes.c_int),
    "emu_hw_micros": ([P], ctypes.c_uint32),
    "emu_hw_usb_read": ([P, P, SIZE], SIZE),
    "emu_hw_set_isr_time": ([P, ctypes.c_int64], None),
    "emu_board_usb_state": ([P], ctypes.c_int32),
    "emu_board_usb_send": ([P, ctypes.c_char_p, SIZE], SIZE),
    "emu_board_reboot_wait": ([P], ctypes.c_int64),
    "emu_board_set_resets": ([P, ctypes.POINTER(_ResetFaults), ctypes.c_double], None),
    "emu_board_reset_counts": ([P, ctypes.POINTER(_ResetCounts)], None),
    "emu_board_counter_totals": ([P, P, SIZE], SIZE),
    "emu_board_watchdog": ([P, ctypes.POINTER(_Wdt)], None),
    "emu_hw_reset_cause": ([P], ctypes.c_uint8),
    "emu_hw_wdt_start": ([P, ctypes.c_uint32], None),
    "emu_hw_wdt_clear": ([P], None),
    # the settings row in flash (emu_nvm.h)
    "emu_board_nvm_write": ([P, ctypes.c_char_p], ctypes.c_int32),
    "emu_board_nvm_row": ([P, P], None),
    "emu_board_nvm_load": ([P, ctypes.c_char_p], None),
    "emu_board_nvm_counters": ([P, ctypes.POINTER(_NvmCounters)], None),
}


def library(naive: bool = False) -> ctypes.CDLL:
    """The built firmware library (the naive build option with naive=True)."""
    if naive in _LIBRARIES:
        return _LIBRARIES[naive]
    name = "firmware_emu._razor_native_naive" if naive else "firmware_emu._razor_native"
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        raise RazorError("the emulated board's firmware is not built: run pip install -e . in the "
                         "project folder (it needs a C compiler)")
    # RAZOR_NATIVE_DIR: a folder with another build of the same sources (the sanitizers' build,
    # docs/firmware.md), loaded instead of the installed one
    other = os.environ.get("RAZOR_NATIVE_DIR")
    lib = ctypes.CDLL(os.path.join(other, os.path.basename(spec.origin)) if other else spec.origin)
    if (ctypes.c_char * 65).in_dll(lib, "RAZOR_TABLES_DIGEST").value.decode() != firmware_tables.digest():
        raise RazorError("the emulated board's firmware was built from other tables than protocol/ "
                         "now has (parameters, scales, axes edited since): run pip install -e . again")
    for fn, (args, result) in _SIGNATURES.items():
        getattr(lib, fn).argtypes = args
        getattr(lib, fn).restype = result
    names = []
    while (n := lib.emu_board_counter_name(len(names))) is not None:
        names.append(n.decode())
    lib.counter_names = tuple(names)
    _LIBRARIES[naive] = lib
    return lib


def param_array(values: dict) -> np.ndarray:
    """Boot values for every parameter in table order (the defaults where values has none)."""
    full = param_table.defaults()
    full.update(values)
    return np.array([full[p.name] for p in param_table.PARAMS], dtype=np.float32)


class NativeBoard:
    """One emulated Razor M0 running the C firmware core."""

    def __init__(self, *, params: dict | None = None, stream_on_boot: bool = False,
                 start_usec: int = 0, serial: bytes = bytes(16), asa: tuple = (128, 128, 128),
                 imu_fault: int = CHIP_OK, mag_fault: int = CHIP_OK, i2c_error_rate: float = 0.0,
                 mag_overflow_rate: float = 0.0, seed: int = 0, naive: bool = False,
                 chip_ppm: float = DEFAULT_CHIP_PPM, mag_ppm: float = DEFAULT_MAG_PPM, ideal: bool = False,
                 i2c_stuck: tuple | None = None, nvm: bytes | None = None):
        """chip_ppm, mag_ppm: the MPU-9250's and AK8963's clocks against the MCU's crystal (+: fast);
        ideal: the bus and USB take no time; i2c_stuck: (every, for) in us: a slave holds SDA low
        every `every`, and clocking SCL frees the bus only `for` after; nvm: the settings row in
        flash at power-on (NVM_ROW_BYTES; None: erased, as a new board's)."""
        self.lib = library(naive)
        self._mem = ctypes.create_string_buffer(self.lib.emu_board_size())
        self._b = ctypes.cast(self._mem, P)
        opt = _Options(start_usec=int(start_usec), imu_fault=imu_fault, mag_fault=mag_fault,
                       i2c_error_rate=float(i2c_error_rate), mag_overflow_rate=float(mag_overflow_rate),
                       seed=int(seed) & (2**64 - 1), imu_ppm=float(chip_ppm), mag_ppm=float(mag_ppm),
                       ideal=int(bool(ideal)),
                       i2c_stuck_period_ns=int(i2c_stuck[0]) * 1000 if i2c_stuck else 0,
                       i2c_stuck_ns=int(i2c_stuck[1]) * 1000 if i2c_stuck else 0)
        self.chip_ppm, self.mag_ppm, self.ideal = float(chip_ppm), float(mag_ppm), bool(ideal)
        opt.serial[:] = list(bytes(serial).ljust(16, b"\0")[:16])
        opt.asa[:] = list(asa)
        self.boot_params = param_array(params or {})
        self.stream_on_boot = bool(stream_on_boot)
        self.serial = bytes(serial).ljust(16, b"\0")[:16]
        self.lib.emu_board_init(self._b, ctypes.byref(opt), self.boot_params.ctypes.data, int(stream_on_boot))
        self.set_resets()  # no reset faults; the watchdog's clock at its default
        if nvm is not None:
            if len(nvm) != NVM_ROW_BYTES:
                raise RazorError(f"a flash row is {NVM_ROW_BYTES} bytes, not {len(nvm)}")
            self.lib.emu_board_nvm_load(self._b, bytes(nvm))
        self._owed = ctypes.c_int32(0)
        self._out = np.zeros(TAKE_BYTES, np.uint8)
        self._ends = np.zeros(TAKE_FRAMES, np.uint32)
        self._msgids = np.zeros(TAKE_FRAMES, np.uint32)
        self._cut = np.zeros(TAKE_FRAMES, np.uint8)
        self._nframes = SIZE(0)
        self._counts = np.zeros(len(self.lib.counter_names), np.uint32)

    @property
    def board_pointer(self):
        """The board's struct, for a CPU that calls the library's board functions on it."""
        return self._b

    @property
    def hw_pointer(self) -> int:
        """The emulated hardware's struct, for a CPU that serves hal.h from it."""
        return self.lib.emu_board_hw(self._b)

    def use_cpu(self, cpu) -> None:
        """Run another firmware on this board from now on: an object with power_on, one_pass
        (1 when it rebooted), next_due, clock, pending, usb_queued, streaming and counters(out, cap), such as
        the ARM image under unicorn (firmware_emu.arm.ArmCpu). It is powered on at once."""
        def guard(fn, default=0):
            def call(*args):
                try:
                    return fn(*args)
                except BaseException as exc:  # noqa: BLE001 - re-raised by run()
                    self._cpu_error = self._cpu_error or exc
                    return default
            return call
        self._cpu_error = None
        self._cpu = _Cpu(_PASS(guard(lambda _: cpu.one_pass())), _POWER_ON(guard(lambda _: cpu.power_on(), None)),
                         _U64(guard(lambda _: cpu.next_due())), _U64(guard(lambda _: cpu.clock())),
                         _U32(guard(lambda _: cpu.pending())), _U32(guard(lambda _: cpu.usb_queued())),
                         _I32(guard(lambda _: cpu.streaming())),
                         _COUNTERS(guard(lambda _, out, cap: cpu.counters(out, cap))),
                         _IRQ(guard(lambda _, at: cpu.irq(at), None)), None)
        self.lib.emu_board_set_cpu(self._b, ctypes.byref(self._cpu))
        self._raise_cpu_error()

    def _raise_cpu_error(self) -> None:
        error, self._cpu_error = getattr(self, "_cpu_error", None), None
        if error is not None:
            raise error

    # --- time and samples -------------------------------------------------------------------

    def run(self, until_usec: int, backlog: int = 0) -> tuple[int, int]:
        """Run the firmware up to emulated time until_usec. Returns (result, owed): REACHED, or
        NEED with what the chips need samples of (OWED_IMU | OWED_MAG), or BACKLOG when the
        transmit ring holds `backlog` samples (0: never stop for that) or the MCU restarted (its
        stream is off: the host decides what comes next)."""
        result = self.lib.emu_board_run(self._b, int(until_usec), int(backlog), ctypes.byref(self._owed))
        self._raise_cpu_error()
        return result, self._owed.value

    @property
    def now_usec(self) -> int:
        return self.lib.emu_board_now(self._b)

    def hardware_model(self) -> dict:
        """What this board's hardware is, for every figure measured on it."""
        timed = not self.ideal
        chip = self.chip_config()
        return {"model": "timed" if timed else "ideal",
                "mpu9250_clock_ppm": self.chip_ppm, "ak8963_clock_ppm": self.mag_ppm,
                "imu_period_us": chip.imu_period_usec, "imu_nominal_period_us": chip.imu_nominal_usec,
                "i2c_hz": 400_000 if timed else None,
                "usb": ("full speed, one IN bank of 63-byte packets, 19 a 1 ms frame (SparkFun SAMD core)"
                        if timed else "instant"),
                "data_ready_irq_latency_us": ([EMU_IRQ_LATENCY_US, EMU_IRQ_LATENCY_US + EMU_IRQ_JITTER_US]
                                              if timed else [0, 0])}

    @property
    def now_ns(self) -> int:
        return self.lib.emu_board_now_ns(self._b)

    def push_imu(self, samples: np.ndarray) -> int:
        """Give IMU_INPUT records (MPU-9250 axes, SI); returns how many the queue took."""
        samples = np.ascontiguousarray(samples, dtype=IMU_INPUT)
        return self.lib.emu_board_push_imu(self._b, samples.ctypes.data, samples.size)

    def push_mag(self, samples: np.ndarray) -> int:
        samples = np.ascontiguousarray(samples, dtype=MAG_INPUT)
        return self.lib.emu_board_push_mag(self._b, samples.ctypes.data, samples.size)

    def chip_config(self) -> ChipConfig:
        c = _ChipConfig()
        self.lib.emu_board_config(self._b, ctypes.byref(c))
        return ChipConfig(c.epoch, bool(c.imu_sampling), bool(c.fifo_enabled), c.imu_period_ns * 1e-3,
                          c.imu_t0_ns * 1e-3, c.gyro_scale, c.accel_scale, c.gyro_dlpf_hz, c.accel_dlpf_hz,
                          bool(c.mag_measuring), c.mag_period_ns * 1e-3, c.mag_t0_ns * 1e-3, c.mag_bits,
                          c.imu_nominal_us)

    def owed_times(self, which: int, count: int) -> np.ndarray:
        """The next `count` sample times (int64 ns) of a chip's grid that the source owes (OWED_IMU
        or OWED_MAG): after what it was given, or after a pause, the first after now."""
        out = np.zeros(max(int(count), 0), np.int64)
        n = self.lib.emu_board_owed_times(self._b, which, out.size, out.ctypes.data)
        return out[:n]

    def pause_source(self, paused: bool) -> None:
        """The source has nothing to give for now (a replay waiting for the stream, or over)."""
        self.lib.emu_board_pause_source(self._b, int(paused))

    # --- the USB cable ----------------------------------------------------------------------

    def take(self, cap: int = TAKE_BYTES) -> tuple[bytes, np.ndarray, np.ndarray, np.ndarray]:
        """Whole frames the host has collected, up to cap bytes: the bytes, where each frame ends,
        its MAVLink message id, and whether a reset of the USB device cut it (a packet of it never
        went out: what reached the host of it is in the bytes)."""
        cap = min(cap, TAKE_BYTES)
        n = self.lib.emu_board_usb_take(self._b, self._out.ctypes.data, cap, self._ends.ctypes.data,
                                        self._msgids.ctypes.data, self._cut.ctypes.data, TAKE_FRAMES,
                                        ctypes.byref(self._nframes))
        k = self._nframes.value
        return (self._out[:n].tobytes(), self._ends[:k].astype(np.int64), self._msgids[:k].copy(),
                self._cut[:k].astype(bool))

    def host_reading(self, reading: bool) -> None:
        """Whether the host program reads what arrives (else its buffers throttle the port)."""
        self.lib.emu_board_usb_host_reading(self._b, int(reading))

    def give(self, data: bytes) -> int:
        """Bytes from the host; returns how many the USB side took (the rest waits)."""
        return self.lib.emu_board_usb_give(self._b, data, len(data))

    @property
    def usb_held(self) -> int:
        """Bytes the firmware wrote that the host side has not taken."""
        return self.lib.emu_board_usb_held(self._b)

    @property
    def usb_collected(self) -> int:
        """Of those, the bytes the host has collected (in its buffers, for take)."""
        return self.lib.emu_board_usb_collected(self._b)

    def usb_held_frames(self, msgid: int) -> int:
        """Frames of one message id among those held."""
        return self.lib.emu_board_usb_held_frames(self._b, msgid)

    def set_connected(self, connected: bool) -> None:
        """Plug or unplug the cable. Unplugged, what the USB side holds is lost with it: take it
        all (and count it) before the next plug."""
        self.lib.emu_board_set_connected(self._b, int(connected))

    # --- state ------------------------------------------------------------------------------

    def counters(self) -> dict:
        """The firmware's own counters (razor_counters)."""
        self.lib.emu_board_counters(self._b, self._counts.ctypes.data, self._counts.size)
        return dict(zip(self.lib.counter_names, map(int, self._counts)))

    def hw_counters(self) -> dict:
        c = _HwCounters()
        self.lib.emu_board_hw_counters(self._b, ctypes.byref(c))
        return {name: int(getattr(c, name)) for name in _HW_COUNTERS}

    def nvm_row(self) -> bytes:
        """The settings row in flash as it is now."""
        out = ctypes.create_string_buffer(NVM_ROW_BYTES)
        self.lib.emu_board_nvm_row(self._b, out)
        return out.raw

    def nvm_counters(self) -> dict:
        """What writing the row took: rows erased, pages written, the CPU's stall (ns), the INT
        edges the stall hid."""
        c = _NvmCounters()
        self.lib.emu_board_nvm_counters(self._b, ctypes.byref(c))
        return {name: int(getattr(c, name)) for name in _NVM_COUNTERS}

    @property
    def firmware_version(self) -> tuple[int, int, int]:
        v = self.lib.emu_board_firmware_version()
        return (v >> 16) & 0xFF, (v >> 8) & 0xFF, v & 0xFF

    @property
    def reboots(self) -> int:
        return self.lib.emu_board_reboots(self._b)

    @property
    def interrupts(self) -> int:
        """Data-ready interrupts the board's CPU has run."""
        return self.lib.emu_board_irqs(self._b)

    @property
    def dropped_reboot(self) -> int:
        return self.lib.emu_board_dropped_reboot(self._b)

    # --- resets -----------------------------------------------------------------------------

    def set_resets(self, hang_every_us: int = 0, chip_reset_every_us: int = 0, brownout_every_us: int = 0,
                   ulp_ppm: float = DEFAULT_ULP_PPM) -> None:
        """The reset faults (each every so often in emulated time, 0: never; firmware_emu.faults)
        and the watchdog's clock against the crystal (ppm, +: fast)."""
        faults = _ResetFaults(int(hang_every_us), int(chip_reset_every_us), int(brownout_every_us))
        self.lib.emu_board_set_resets(self._b, ctypes.byref(faults), float(ulp_ppm))
        self.ulp_ppm = float(ulp_ppm)

    def reset_counts(self) -> dict:
        """MCU resets by cause (watchdog, brownout, software) and the reset faults injected (hangs,
        chip_resets, brownouts)."""
        c = _ResetCounts()
        self.lib.emu_board_reset_counts(self._b, ctypes.byref(c))
        return {name: int(getattr(c, name)) for name in _RESET_COUNTS}

    def counter_totals(self) -> dict:
        """The firmware's counters summed over every boot of this board (counters() are the
        firmware's own, since its last boot)."""
        out = np.zeros(len(self.lib.counter_names), np.uint64)
        self.lib.emu_board_counter_totals(self._b, out.ctypes.data, out.size)
        return dict(zip(self.lib.counter_names, map(int, out)))

    def watchdog(self) -> dict:
        """The emulated WDT: running, its period (cycles of its clock and us), and its clock's ppm."""
        w = _Wdt()
        self.lib.emu_board_watchdog(self._b, ctypes.byref(w))
        period = w.cycles / (1024.0 * (1 + w.ulp_ppm * 1e-6)) * 1e6 if w.cycles else None
        return {"running": bool(w.running), "cycles": w.cycles, "period_us": period, "ulp_ppm": w.ulp_ppm,
                "clears": int(w.clears), "starts": int(w.starts)}

    @property
    def streaming(self) -> bool:
        return bool(self.lib.emu_board_streaming(self._b))

    @property
    def pending(self) -> int:
        """Samples in the firmware's transmit ring."""
        return self.lib.emu_board_pending(self._b)

    def peek(self, address: int, reg: int) -> int:
        """A chip register as it is (no read side effects)."""
        return self.lib.emu_board_peek(self._b, address, reg)

    def advance_chips(self, t_usec: int) -> None:
        """Let the chips take the samples due by t_usec without running the firmware."""
        self.lib.emu_board_advance_chips(self._b, int(t_usec))

    def i2c(self, address: int, tx: bytes, rx_len: int = 0) -> tuple[int, bytes]:
        """A transfer on the emulated bus, bypassing the firmware: (hal result, bytes read)."""
        rx = ctypes.create_string_buffer(max(rx_len, 1))
        result = self.lib.emu_board_i2c(self._b, address, tx, len(tx), ctypes.cast(rx, P), rx_len)
        return result, rx.raw[:rx_len]
