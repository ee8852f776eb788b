"""The firmware's ARM image in the loop: the core cross-compiled for the SAMD21's Cortex-M0+ and run
by the unicorn CPU emulator, every call through hal.h served by an emulated board's hardware (the
same register-level chips, clock and USB bytes the host build runs on).

``build_image(folder)`` compiles firmware/core with the minimal board of firmware/image for the
Cortex-M0+ (Debian's arm-none-eabi-gcc, newlib-nano, soft float, warnings as errors) and links it
at the application address behind the bootloader (0x2000). ``ArmCpu(image, native)`` then makes
that image the CPU of a ``NativeBoard``: the board's own event loop (emu_board.c) calls the image's
entry points through unicorn, and unicorn stops at each hal.h function's first instruction, where
the call is served from the board's emulated hardware and returned from. unicorn 2 models the
Cortex-M0 but no NVIC: the image's one interrupt, the NMI that the MPU-9250's INT line raises
(``image_nmi``), is run by the runner: between passes by a call, and for an edge during a hal.h
call (a bus recovery takes time) when that call returns, as if it had preempted it: the
call's return goes to ``image_preempted``, which runs the handler for each such edge, micros()
reading each edge's own time, then returns the call's result to its caller.

With ``counting(True)`` every instruction executed is counted, and its cycles on the M0+ are added up
from the core's documented timings (ARM DDI 0484C, Cortex-M0+ TRM, table 3-1: one cycle for data
processing and the single-cycle multiplier the SAMD21 has, two for a load or store, 1 + N for
LDM/STM/PUSH/POP of N registers, 3 + N for a POP into PC, 2 for a taken branch, 1 not taken, 3
for BL, 2 for BX/BLX), with no flash wait states: at 48 MHz the SAMD21 needs one, which its NVM
read cache hides in loops (an approximation: straight-line code from flash costs up to about a
quarter more).
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from dataclasses import dataclass

from protocol import RazorError, firmware_tables

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CORE = os.path.join(ROOT, "firmware", "core")
IMAGE = os.path.join(ROOT, "firmware", "image")
LINKER_SCRIPT = os.path.join(IMAGE, "razor_m0_app.ld")
ARM_GCC = "arm-none-eabi-gcc"
ARM_SIZE = "arm-none-eabi-size"
# the SAMD21G18 and the Arduino SAMD core's optimisation (-Os), C11, warnings as errors
ARM_FLAGS = ["-mcpu=cortex-m0plus", "-mthumb", "-mfloat-abi=soft", "-Os", "-g", "-std=c11", "-Wall",
             "-Wextra", "-Werror", "-Wpedantic", "-Wshadow", "-Wundef", "-Wdouble-promotion",
             "-Wno-address-of-packed-member", "-ffunction-sections", "-fdata-sections"]
LINK_FLAGS = ["--specs=nano.specs", "-nostartfiles", "-Wl,--gc-sections", "-Wl,--no-warn-rwx-segments"]
FLASH = (0x0000_0000, 0x0004_0000)  # 256 KB; the image starts at 0x2000, behind the bootloader
RAM = (0x2000_0000, 0x0000_8000)  # 32 KB
HALT = 0x0003_FFF0  # a return address no code lives at: a call into the image ends there
STACK_PAINT = 0x5A5A5A5A
HAL = ("hal_i2c_start", "hal_i2c_poll", "hal_i2c_abort", "hal_i2c_recover", "hal_micros", "hal_usb_read",
       "hal_usb_state", "hal_usb_send", "hal_reboot", "hal_serial_number", "image_irq_pending",
       "hal_reset_cause", "hal_watchdog_start", "hal_watchdog_feed", "hal_nvm_read", "hal_nvm_write")
NVM_ROW = 256  # HAL_NVM_ROW_BYTES
TIMED = ("hal_i2c_recover",)  # the calls during which time passes (and edges come)
# The SERCOM's I2C master interrupt, once per byte on the bus (MB or SB) and once at the STOP, as
# the board layer's handler (firmware/razor_m0/i2c_sercom.c) runs it: exception entry and return
# (15 cycles each on the M0+, TRM 5.5), the flags read and cleared, DATA moved, the next command
# written, the pointers advanced (about 35). The image does not contain it (the board layer is the
# sketch's), so the runner charges it per byte: SERCOM_ISR_CYCLES.
SERCOM_ISR_CYCLES = 65
# A packet put in the free USB bank through the Arduino core (hal_usb_send: Serial_::write, then
# USBDeviceClass::send's checks, its memcpy into the endpoint's cache buffer at about 5 cycles a
# byte, and the bank's four register writes), charged per packet: USB_SEND_CYCLES + 5 per byte.
USB_SEND_CYCLES, USB_SEND_CYCLES_PER_BYTE = 60, 5
IMAGE_PARAMS, IMAGE_STREAM = 1, 2  # image_options (firmware/image/image.c)


class ArmError(RazorError):
    """The ARM image cannot be built (no cross-compiler) or run (no unicorn)."""


@dataclass(frozen=True)
class Image:
    elf: str
    text: int  # bytes of code and constants in flash
    data: int  # initialised RAM, also stored in flash
    bss: int  # zeroed RAM, the stack reservation included

    @property
    def flash(self) -> int:
        return self.text + self.data

    @property
    def ram(self) -> int:
        return self.data + self.bss


def cross_compiler() -> str:
    path = shutil.which(ARM_GCC)
    if path is None:
        raise ArmError(f"{ARM_GCC} is not installed: apt-get install gcc-arm-none-eabi "
                       "libnewlib-arm-none-eabi")
    return path


def build_image(folder: str) -> Image:
    """Compile and link the ARM image into folder; its ELF and sizes (arm-none-eabi-size)."""
    gcc = cross_compiler()
    generated = os.path.join(folder, "generated")
    sources = (sorted(os.path.join(CORE, f) for f in os.listdir(CORE) if f.endswith(".c"))
               + sorted(os.path.join(IMAGE, f) for f in os.listdir(IMAGE) if f.endswith(".c"))
               + firmware_tables.generate(generated))
    objects = []
    for source in sources:
        obj = os.path.join(folder, os.path.basename(source)[:-2] + ".o")
        _run([gcc, *ARM_FLAGS, f"-I{CORE}", f"-I{generated}", "-c", source, "-o", obj])
        objects.append(obj)
    elf = os.path.join(folder, "razor_m0.elf")
    _run([gcc, *ARM_FLAGS, *LINK_FLAGS, "-T", LINKER_SCRIPT, *objects, "-lm", "-o", elf,
          f"-Wl,-Map={elf[:-4]}.map"])
    out = _run([shutil.which(ARM_SIZE) or ARM_SIZE, "-B", elf])
    text, data, bss = map(int, out.splitlines()[1].split()[:3])
    return Image(elf, text, data, bss)


def _run(argv) -> str:
    result = subprocess.run(argv, capture_output=True, text=True)
    if result.returncode != 0:
        raise ArmError(f"{os.path.basename(argv[0])} failed: {(result.stderr or result.stdout).strip()}")
    return result.stdout


@dataclass
class Cost:
    """Instructions executed and their cycles on a Cortex-M0+ (see the module's docstring)."""

    instructions: int = 0
    cycles: int = 0
    isr_cycles: int = 0  # the SERCOM interrupt's, charged per bus byte (SERCOM_ISR_CYCLES)
    usb_cycles: int = 0  # the Arduino core's part of each USB packet (USB_SEND_CYCLES)


class ArmCpu:
    """The ARM image as a NativeBoard's CPU."""

    def __init__(self, image: Image, native):
        try:
            import unicorn
            from unicorn import arm_const as arm
        except ImportError as exc:
            raise ArmError(f"the ARM image runs under unicorn: pip install unicorn ({exc})") from None
        from elftools.elf.elffile import ELFFile

        self.native = native
        self.arm = arm
        self.uc = unicorn.Uc(unicorn.UC_ARCH_ARM, unicorn.UC_MODE_THUMB | unicorn.UC_MODE_MCLASS)
        self.uc.ctl_set_cpu_model(arm.UC_CPU_ARM_CORTEX_M0)
        self.uc.mem_map(*FLASH)
        self.uc.mem_map(*RAM)
        with open(image.elf, "rb") as f:
            elf = ELFFile(f)
            for segment in elf.iter_segments():
                if segment["p_type"] == "PT_LOAD" and segment["p_memsz"]:
                    body = segment.data() + bytes(segment["p_memsz"] - segment["p_filesz"])
                    self.uc.mem_write(segment["p_vaddr"], body)  # .data in place: no copy needed
            self.symbols = {s.name: s["st_value"] & ~1 for s in elf.get_section_by_name(".symtab").iter_symbols()
                            if s.name}
        self.stack_top = self.symbols["__stack_top__"]
        self.stack_bottom = self.symbols["__stack_bottom__"]
        self.uc.mem_write(self.stack_bottom, STACK_PAINT.to_bytes(4, "little") * ((self.stack_top - self.stack_bottom) // 4))
        self.lib = native.lib
        self.hw = native.hw_pointer
        self.board = native.board_pointer
        self._edges: list[int] = []  # INT edges during the hal.h call being served
        self._running = False  # unicorn is executing the image
        self.rebooted = False
        self.error: BaseException | None = None
        serving = {"hal_i2c_start": self._i2c_start, "hal_i2c_poll": self._i2c_poll,
                   "hal_i2c_abort": self._i2c_abort, "hal_i2c_recover": self._i2c_recover,
                   "hal_micros": self._micros, "hal_usb_read": self._usb_read,
                   "hal_usb_state": self._usb_state, "hal_usb_send": self._usb_send,
                   "hal_reboot": self._reboot, "hal_serial_number": self._serial,
                   "image_irq_pending": self._irq_pending, "hal_reset_cause": self._reset_cause,
                   "hal_watchdog_start": self._watchdog_start, "hal_watchdog_feed": self._watchdog_feed,
                   "hal_nvm_read": self._nvm_read, "hal_nvm_write": self._nvm_write}
        for name in HAL:
            address = self.symbols[name]
            self.uc.hook_add(unicorn.UC_HOOK_CODE, self._served(serving[name], name in TIMED), begin=address,
                             end=address)
        self.cost = Cost()
        self._count_hook = None
        self._classes: dict[int, tuple[int, bool, int]] = {}
        self._last = None
        self._in_pass = False
        self._rx = ctypes.create_string_buffer(512)
        self._xfer_rx = ctypes.create_string_buffer(256)  # the transfer under way reads into this
        self._xfer: tuple[int, int, int] | None = None  # its rx address in the image, length, bus bytes
        self._counters = (ctypes.c_uint32 * 64)()
        native.use_cpu(self)

    # --- calls into the image ---------------------------------------------------------------

    def call(self, name: str, *args: int) -> int:
        """Call a function of the image with up to four word arguments; its 64-bit result."""
        uc, arm = self.uc, self.arm
        for reg, value in zip((arm.UC_ARM_REG_R0, arm.UC_ARM_REG_R1, arm.UC_ARM_REG_R2, arm.UC_ARM_REG_R3), args):
            uc.reg_write(reg, value & 0xFFFFFFFF)
        uc.reg_write(arm.UC_ARM_REG_SP, self.stack_top)
        uc.reg_write(arm.UC_ARM_REG_LR, HALT | 1)
        self._last = None
        self._running = True
        try:
            uc.emu_start(self.symbols[name] | 1, HALT)
        finally:
            self._running = False
        if self.error is not None:
            error, self.error = self.error, None
            raise error
        return uc.reg_read(arm.UC_ARM_REG_R0) | (uc.reg_read(arm.UC_ARM_REG_R1) << 32)

    def power_on(self) -> None:
        boot = self.native.boot_params
        self.uc.mem_write(self.symbols["image_params"], boot.tobytes())
        options = IMAGE_PARAMS | (IMAGE_STREAM if self.native.stream_on_boot else 0)
        self.uc.mem_write(self.symbols["image_options"], options.to_bytes(4, "little"))
        self.call("image_power_on")

    def one_pass(self) -> int:
        self.rebooted = False
        self._in_pass = True  # what the board's own loop runs: the cost counted
        try:
            self.call("image_pass")
        finally:
            self._in_pass = False
        return int(self.rebooted)

    def next_due(self) -> int:
        return self.call("image_next_due")

    def clock(self) -> int:
        return self.call("image_clock")

    def pending(self) -> int:
        return self.call("image_pending") & 0xFFFFFFFF

    def usb_queued(self) -> int:
        return self.call("image_usb_queued") & 0xFFFF

    def streaming(self) -> int:
        return self.call("image_streaming") & 0xFFFFFFFF

    def irq(self, at_ns: int) -> None:
        """The INT line rose: its handler runs at at_ns (now between passes; at the end of the
        hal.h call being served, if the image is running)."""
        if self._running:
            self._edges.append(at_ns)
            return
        self.lib.emu_hw_set_isr_time(self.hw, at_ns)
        self._in_pass = True  # the board's CPU runs it: its cost counts
        try:
            self.call("image_nmi")
        finally:
            self._in_pass = False
            self.lib.emu_hw_set_isr_time(self.hw, -1)

    def counters(self, out, cap: int) -> int:
        n = min(self.call("image_read_counters") & 0xFFFFFFFF, cap)
        raw = self.uc.mem_read(self.symbols["image_counters"], 4 * n)
        ctypes.memmove(out, bytes(raw), 4 * n)
        return n

    def stack_used(self) -> int:
        """The deepest the stack has been (bytes), from the paint left untouched below it."""
        words = self.uc.mem_read(self.stack_bottom, self.stack_top - self.stack_bottom)
        paint = STACK_PAINT.to_bytes(4, "little")
        untouched = 0
        while untouched < len(words) and words[untouched:untouched + 4] == paint:
            untouched += 4
        return len(words) - untouched

    # --- hal.h, served ------------------------------------------------------------------------

    def _served(self, serve, timed: bool):
        def hook(uc, address, size, user):
            try:
                result = serve(uc)
            except BaseException as exc:  # noqa: BLE001 - reported by call() once unicorn stops
                self.error = exc
                uc.emu_stop()
                return
            if result is None:
                return
            uc.reg_write(self.arm.UC_ARM_REG_R0, result & 0xFFFFFFFF)
            if timed and self._edges:  # preempted meanwhile: the handler runs, then the caller
                uc.reg_write(self.arm.UC_ARM_REG_PC, self.symbols["image_preempted"] | 1)
            else:
                uc.reg_write(self.arm.UC_ARM_REG_PC, uc.reg_read(self.arm.UC_ARM_REG_LR))
        return hook

    def _irq_pending(self, uc) -> int:
        if self._edges:
            self.lib.emu_hw_set_isr_time(self.hw, self._edges.pop(0))
            return 1
        self.lib.emu_hw_set_isr_time(self.hw, -1)
        return 0

    def _args(self, uc, n: int) -> list[int]:
        arm = self.arm
        regs = [uc.reg_read(r) for r in (arm.UC_ARM_REG_R0, arm.UC_ARM_REG_R1, arm.UC_ARM_REG_R2, arm.UC_ARM_REG_R3)]
        if n > 4:
            sp = uc.reg_read(arm.UC_ARM_REG_SP)
            regs += [int.from_bytes(uc.mem_read(sp + 4 * k, 4), "little") for k in range(n - 4)]
        return regs[:n]

    def _i2c_start(self, uc) -> int:
        address, tx, tx_len, rx, rx_len = self._args(uc, 5)
        if rx_len > len(self._xfer_rx):
            return -2  # HAL_I2C_ERROR
        data = bytes(uc.mem_read(tx, tx_len)) if tx_len else b""
        result = self.lib.emu_hw_i2c_start(self.hw, address, data, tx_len, self._xfer_rx, rx_len)
        if result == 1:  # HAL_I2C_BUSY: started; its bytes go on as emulated time passes
            self._xfer = (rx, rx_len, 1 + tx_len + rx_len + (1 if tx_len and rx_len else 0))
        return result

    def _i2c_poll(self, uc) -> int:
        result = self.lib.emu_hw_i2c_poll(self.hw)
        if result != 1 and self._xfer is not None:  # over: what it read reaches the image's buffer,
            rx, rx_len, nbytes = self._xfer  # and its interrupts their cycles
            self._xfer = None
            if rx_len:
                uc.mem_write(rx, self._xfer_rx.raw[:rx_len])
            if self._count_hook is not None:
                self.cost.isr_cycles += (nbytes + 1) * SERCOM_ISR_CYCLES
        return result

    def _i2c_abort(self, uc) -> None:
        self._xfer = None
        self.lib.emu_hw_i2c_abort(self.hw)
        return 0

    def _i2c_recover(self, uc) -> int:
        self._xfer = None
        return self.lib.emu_hw_i2c_recover(self.hw)

    def _micros(self, uc) -> int:
        return self.lib.emu_hw_micros(self.hw)

    def _usb_read(self, uc) -> int:
        buf, cap = self._args(uc, 2)
        n = self.lib.emu_hw_usb_read(self.hw, self._rx, min(cap, len(self._rx)))
        if n:
            uc.mem_write(buf, self._rx.raw[:n])
        return n

    def _usb_state(self, uc) -> int:
        return self.lib.emu_board_usb_state(self.board)

    def _usb_send(self, uc) -> int:
        data, n = self._args(uc, 2)
        sent = self.lib.emu_board_usb_send(self.board, bytes(uc.mem_read(data, n)), n)
        if sent and self._count_hook is not None:
            self.cost.usb_cycles += USB_SEND_CYCLES + USB_SEND_CYCLES_PER_BYTE * n
        return sent

    def _reboot(self, uc) -> None:
        self.lib.emu_board_reboot_wait(self.board)  # the packet in the bank goes out first
        self.rebooted = True
        uc.emu_stop()  # the MCU restarts: the board's loop powers it on again

    def _reset_cause(self, uc) -> int:
        return self.lib.emu_hw_reset_cause(self.hw)

    def _watchdog_start(self, uc) -> int:
        (timeout_ms,) = self._args(uc, 1)
        self.lib.emu_hw_wdt_start(self.hw, timeout_ms)
        return 0

    def _watchdog_feed(self, uc) -> int:
        self.lib.emu_hw_wdt_clear(self.hw)
        return 0

    def _serial(self, uc) -> int:
        (out,) = self._args(uc, 1)
        uc.mem_write(out, self.native.serial)
        return 0

    def _nvm_read(self, uc) -> int:
        (row,) = self._args(uc, 1)
        buf = ctypes.create_string_buffer(NVM_ROW)
        self.lib.emu_board_nvm_row(self.board, buf)
        uc.mem_write(row, buf.raw)
        return 0

    def _nvm_write(self, uc) -> int:
        """The board's flash row written, the CPU stalled meanwhile (edges then are dropped by the
        board, as the sketch drops them)."""
        (row,) = self._args(uc, 1)
        return self.lib.emu_board_nvm_write(self.board, bytes(uc.mem_read(row, NVM_ROW)))

    # --- counting -----------------------------------------------------------------------------

    def counting(self, on: bool) -> None:
        """Count every instruction of the main loop's passes from now on into cost (slow: a Python
        call for each)."""
        import unicorn

        if on and self._count_hook is None:
            self._count_hook = self.uc.hook_add(unicorn.UC_HOOK_CODE, self._count, begin=FLASH[0], end=FLASH[1] - 1)
        elif not on and self._count_hook is not None:
            self.uc.hook_del(self._count_hook)
            self._count_hook = None
        self.uc.ctl_flush_tb()  # code translated before was translated without the hook

    def _count(self, uc, address, size, user):
        if not self._in_pass:
            return  # the emulator's own questions (when next due, how many pending) are not the board's
        last = self._last
        if last is not None and last[1] and address != last[0]:
            self.cost.cycles += 1  # the conditional branch before this one was taken
        kind = self._classes.get(address)
        if kind is None:
            kind = self._classes[address] = _classify(int.from_bytes(uc.mem_read(address, 2), "little"), address, size)
        cycles, conditional, nxt = kind
        self.cost.instructions += 1
        self.cost.cycles += cycles
        self._last = (nxt, conditional)


def _classify(op: int, address: int, size: int) -> tuple[int, bool, int]:
    """(cycles, conditional branch, address of the next instruction) of a Thumb instruction on
    the Cortex-M0+ (TRM table 3-1)."""
    nxt = address + size
    if size == 4:
        return 3, False, nxt  # BL; MRS, MSR, DMB, DSB, ISB take 3 as well
    if (op & 0xF000) == 0xD000 and (op & 0x0F00) not in (0x0E00, 0x0F00):
        return 1, True, nxt  # B<cond>: 1, and 1 more when taken
    if (op & 0xF800) == 0xE000:
        return 2, False, nxt  # B
    if (op & 0xFF00) == 0x4700:
        return 2, False, nxt  # BX, BLX
    if (op & 0xFE00) == 0xBC00:  # POP: 1 + N, into PC 3 + N
        n = bin(op & 0xFF).count("1")
        return (3 + n) if op & 0x100 else 1 + n, False, nxt
    if (op & 0xFE00) == 0xB400:  # PUSH
        return 1 + bin(op & 0x1FF).count("1"), False, nxt
    if (op & 0xF000) == 0xC000:  # LDM, STM
        return 1 + bin(op & 0xFF).count("1"), False, nxt
    if (op & 0xF800) == 0x4800 or (op & 0xF000) in (0x5000, 0x6000, 0x7000, 0x8000, 0x9000):
        return 2, False, nxt  # loads and stores
    if (op & 0xFF87) == 0x4687:
        return 2, False, nxt  # MOV PC, Rm
    return 1, False, nxt
