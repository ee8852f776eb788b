"""A board still on SparkFun's stock firmware, emulated (``razor-emu --firmware stock``): what most
Razor M0s arrive with, so that the host's handling of one is tested as the project's firmware is.

It prints the stock firmware's lines (``protocol.sparkfun``) of the simulated motion at its rate,
100 Hz at first: time in ms, the accelerometer (g) and gyro (deg/s) in the MPU-9250's axes, the
magnetometer (uT) in the AK8963's, two decimals. Like the real one it takes single characters as
commands (columns on and off, the rate, the full scales, a pause), answers some with a line, and
keeps every change as if saved to flash; every character it is sent is counted
(``counters()["chars_received"]``), so tests can check that a host never sent it one. It offers
what the emulator's loop asks of a board (``firmware_emu.board.Board``): run, the USB side's
take/give, counters.
"""

from __future__ import annotations

import numpy as np

from firmware_emu.board import DEFAULT_SERIAL
from firmware_emu.native import BACKLOG, REACHED
from firmware_emu.sensor_model import SensorConfig
from protocol import sensors, sparkfun
from protocol.device import RAZOR_PID, RAZOR_VID
from protocol.recording import HIGHRES_IMU

NOT_A_SAMPLE = 0xFFFFFFFF  # the message id NativeBoard.take gives a frame that is not MAVLink 2

BUFFER_BYTES = 4096  # what the USB side holds; lines beyond it are dropped, counted


class StockBoard:
    def __init__(self, source, *, uptime_usec: int = 0, serial: bytes = DEFAULT_SERIAL):
        self.source = source
        self.native = self  # the emulator talks to the board and its USB side through one object
        self.serial = bytes(serial)
        self.columns = sparkfun.DEFAULT
        self.rate_hz = 100
        self.accel_fsr, self.gyro_fsr = 2, 2000
        self.paused = False
        self.now_usec = int(uptime_usec)
        self.boot_at = self.now_usec
        self.boot_params = {}
        self._next = self.now_usec + self._period()
        self._lines: list[bytes] = []
        self._held = 0
        self.connected = True
        self.n = {"samples_emitted": 0, "lines_sent": 0, "dropped_overflow": 0, "chars_received": 0,
                  "commands": 0, "skipped_sensor": 0, "heartbeats": 0, "ctrl_dropped": 0,
                  "param_rejects": 0}
        self.reboots = self.dropped_reboot = 0
        self.streaming = True
        self.pending = 0

    def params_in_force(self) -> dict:
        return dict(self.boot_params)  # it has none: its settings are its own (letters typed at it)

    def _period(self) -> int:
        return int(round(1e6 / self.rate_hz))

    # --- the firmware's loop ----------------------------------------------------------------

    def run(self, until_usec: int, backlog: int = 0) -> int:
        """Print the lines due by until_usec (or stop once `backlog` lines wait unread)."""
        while self._next <= until_usec:
            if backlog and len(self._lines) >= backlog:
                return BACKLOG
            count = max(1, min(int((until_usec - self._next) // self._period()) + 1, 1000))
            times = self._next + self._period() * np.arange(count, dtype=np.int64)
            if backlog:
                times = times[:max(1, backlog - len(self._lines))]
            self._print(times)
            self._next = int(times[-1]) + self._period()
        self.now_usec = max(self.now_usec, until_usec)
        return REACHED

    def _print(self, times: np.ndarray) -> None:
        cfg = SensorConfig(odr_hz=self.rate_hz, gyro_dlpf_hz=5.0, accel_dlpf_hz=5.05)  # the DMP's 5 Hz filter
        block = self.source.simulator.imu(times, cfg)
        field = self.source.simulator.mag(times)
        accel = sensors.body_to_chip(block.accel, sensors.IMU_AXES) / sensors.STANDARD_GRAVITY
        gyro = np.degrees(sensors.body_to_chip(block.gyro, sensors.IMU_AXES))
        mag = sensors.body_to_chip(field, sensors.MAG_AXES) / sensors.GAUSS_PER_UT
        accel = np.clip(accel, -self.accel_fsr, self.accel_fsr)
        gyro = np.clip(gyro, -self.gyro_fsr, self.gyro_fsr)
        ms = (times - self.boot_at) // 1000
        for k in range(times.size):
            values = {"t": ms[k], "a": accel[k], "g": gyro[k], "m": mag[k], "q": block.truth_q[k],
                      "e": (0.0, 0.0, 0.0), "h": 0.0}
            if not self.paused:
                self.n["samples_emitted"] += 1
                self._out(sparkfun.format_line(self.columns, values).encode(), sample=True)

    def _out(self, line: bytes, sample: bool = False) -> None:
        if not self.connected or self._held + len(line) > BUFFER_BYTES:
            if sample:
                self.n["dropped_overflow"] += 1
            return
        self._lines.append(line)
        self._held += len(line)

    def _command(self, c: str) -> None:
        """What the stock firmware does with a character (and saves to flash)."""
        if c in sparkfun.TOGGLES:
            self.columns = "".join(x for x in sparkfun.ORDER if (x in self.columns) != (x == c))
        elif c == " ":
            self.paused = not self.paused
        elif c == "r":
            rates = sparkfun.RATES_HZ
            self.rate_hz = rates[(rates.index(self.rate_hz) + 1) % len(rates)]
            self._out(f"IMU rate set to {self.rate_hz} Hz\r\n".encode())
        elif c == "A":
            self.accel_fsr = sparkfun.ACCEL_FSR_G[(sparkfun.ACCEL_FSR_G.index(self.accel_fsr) + 1) % 4]
            self._out(f"Accel FSR set to +/-{self.accel_fsr} g\r\n".encode())
        elif c == "G":
            self.gyro_fsr = sparkfun.GYRO_FSR_DPS[(sparkfun.GYRO_FSR_DPS.index(self.gyro_fsr) + 1) % 4]
            self._out(f"Gyro FSR set to +/-{self.gyro_fsr} dps\r\n".encode())
        else:
            return
        self.n["commands"] += 1

    # --- the USB side -------------------------------------------------------------------------

    def take(self, cap: int = BUFFER_BYTES) -> tuple[bytes, np.ndarray, np.ndarray, np.ndarray]:
        """Whole lines, as NativeBoard.take gives frames: the bytes, the ends, a message id per
        line (HIGHRES_IMU for a sample line, as the emulator counts samples) and no cut ones."""
        out, ends, kinds, size = [], [], [], 0
        while self._lines and size + len(self._lines[0]) <= cap:
            line = self._lines.pop(0)
            out.append(line)
            size += len(line)
            ends.append(size)
            kinds.append(HIGHRES_IMU if line[:1].isdigit() else NOT_A_SAMPLE)  # a command's reply is not
        self._held -= size
        self.n["lines_sent"] += len(ends)
        return (b"".join(out), np.array(ends, dtype=np.int64), np.array(kinds, dtype=np.uint32),
                np.zeros(len(ends), bool))

    def host_reading(self, reading: bool) -> None:
        """A stock board's lines wait for the host whether it reads or not."""

    def give(self, data: bytes) -> int:
        self.n["chars_received"] += len(data)
        for c in data.decode("latin-1"):
            self._command(c)
        return len(data)

    def set_connected(self, connected: bool) -> None:
        """As NativeBoard's: the lines held stay for the emulator to take and count as lost."""
        self.connected = connected

    @property
    def usb_held(self) -> int:
        return self._held

    @property
    def usb_collected(self) -> int:
        return self._held

    def usb_held_frames(self, msgid: int) -> int:
        """Sample lines held (for the emulator's count of what is pending)."""
        return sum(line[:1].isdigit() for line in self._lines)

    def counters(self) -> dict:
        return dict(self.n)

    def hw_counters(self) -> dict:
        return {}

    def reset_counts(self) -> dict:
        return {}  # no watchdog, no reset faults

    def watchdog(self) -> dict:
        return {"running": False}


    def hardware_model(self) -> dict:
        return {"model": "stock firmware's lines of text"}

    def describe(self) -> dict:
        return {"firmware": "SparkFun stock (emulated)", "serial": self.serial.hex(),
                "vendor_id": RAZOR_VID, "product_id": RAZOR_PID}
