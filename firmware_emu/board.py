"""An emulated Razor M0: the C firmware core on the emulated hardware, fed by a sample source.

There is one firmware: ``Board`` runs the core compiled for the host (``firmware_emu.native``),
with the chips' register model taking samples from a ``SimSource`` or ``ReplaySource`` as its run
loop needs them. Bytes go in and whole frames come out; there is no port here (the emulator puts
a pty in front of it; ``razor-sim`` reads the frames directly).
"""

from __future__ import annotations

import hashlib

from firmware_emu.faults import CHIP_FAULTS, FaultSpec
import numpy as np

from firmware_emu.native import BACKLOG, DEFAULT_CHIP_PPM, DEFAULT_MAG_PPM, NEED, NativeBoard
from protocol import params as param_table
from protocol.device import RAZOR_PID, RAZOR_VID
from protocol.sensors import ACCEL_LSB_PER_G, GYRO_LSB_PER_DPS, accel_scale, gyro_scale

DEFAULT_SERIAL = hashlib.sha256(b"razor-emu board").digest()[:16]
# An AK8963's fuse ROM: sensitivity adjustments of about +19, +20 and +15 %, as real parts have
DEFAULT_ASA = (176, 179, 166)
BACKLOG_SAMPLES = 8  # a reader that keeps up: time waits once this many samples queue up


class Board:
    def __init__(self, source, *, params: dict | None = None, faults: FaultSpec | None = None,
                 seed: int = 0, uptime_usec: int = 0, stream_on_boot: bool = False,
                 serial: bytes = DEFAULT_SERIAL, chip_ppm: float | None = None, mag_ppm: float | None = None,
                 ideal: bool = False, nvm: bytes | None = None):
        """chip_ppm, mag_ppm: the MPU-9250's and AK8963's clocks against the MCU's crystal (default:
        the source's, else DEFAULT_CHIP_PPM and DEFAULT_MAG_PPM); ideal: the bus and USB take no
        time (the hardware model of tests that need it); nvm: the settings row in flash at
        power-on (None: erased, a new board's)."""
        faults = faults or FaultSpec()
        if chip_ppm is None:
            chip_ppm = getattr(source, "chip_ppm", DEFAULT_CHIP_PPM)
        if mag_ppm is None:
            mag_ppm = getattr(source, "mag_ppm", DEFAULT_MAG_PPM)
        self.source = source
        self.serial = bytes(serial)
        self.boot_params = param_table.defaults()
        self.boot_params.update(source.default_params)  # what the source dictates
        self.boot_params.update(param_table.validate(params or {}))
        self.native = NativeBoard(
            params=self.boot_params, stream_on_boot=stream_on_boot, start_usec=uptime_usec,
            serial=self.serial, asa=DEFAULT_ASA, imu_fault=CHIP_FAULTS.index(faults.imu),
            mag_fault=CHIP_FAULTS.index(faults.mag), i2c_error_rate=faults.i2c,
            mag_overflow_rate=faults.hofl, seed=seed, naive=faults.naive, chip_ppm=chip_ppm,
            mag_ppm=mag_ppm, ideal=ideal, nvm=nvm,
            i2c_stuck=(faults.i2c_stuck.period_usec, faults.i2c_stuck.duration_usec) if faults.i2c_stuck else None)
        self.native.set_resets(faults.hang, faults.chip_reset, faults.brownout)
        source.attach(self.native)

    def params_in_force(self) -> dict:
        """The parameters as the chips' registers have them now (the rate and the two ranges, as
        set since boot by any host), the rest as booted; before the MPU-9250 samples, as booted."""
        chip = self.native.chip_config()
        if not chip.imu_sampling or chip.imu_nominal_usec <= 0:
            return dict(self.boot_params)
        nearest = lambda table, scale, of: float(min(table, key=lambda fsr: abs(of(fsr) - scale)))
        return {**self.boot_params, "IMU_ODR_HZ": 1e6 / chip.imu_nominal_usec,
                "IMU_GYRO_FSR": nearest(GYRO_LSB_PER_DPS, chip.gyro_scale, gyro_scale),
                "IMU_ACCEL_FSR": nearest(ACCEL_LSB_PER_G, chip.accel_scale, accel_scale)}

    @property
    def now_usec(self) -> int:
        return self.native.now_usec

    def run(self, until_usec: int, backlog: int = 0) -> int:
        """Run the firmware to emulated time until_usec, feeding the chips from the source.
        Returns native.REACHED, or native.BACKLOG when `backlog` samples wait in the firmware's
        transmit ring (the host should read first)."""
        while True:
            self.source.sync(self.native)
            result, owed = self.native.run(until_usec, backlog)
            if result != NEED:
                return result
            self.source.fill(self.native, owed)

    def collect(self, until_usec: int) -> tuple[bytes, np.ndarray, np.ndarray]:
        """Run to until_usec as a host that reads at once would: the frames the host collected,
        in order, the end offset of each and its MAVLink message id (no pty, no faults on the way)."""
        chunks, ends, ids, size = [], [], [], 0
        while True:
            result = self.run(until_usec, backlog=BACKLOG_SAMPLES)
            while True:
                data, frame_ends, msgids, _ = self.native.take()
                if not frame_ends.size:
                    break
                chunks.append(data)
                ends.append(frame_ends + size)
                ids.append(msgids)
                size += len(data)
            if result != BACKLOG:
                if not ends:
                    return b"", np.zeros(0, np.int64), np.zeros(0, np.uint32)
                return b"".join(chunks), np.concatenate(ends), np.concatenate(ids)

    def describe(self) -> dict:
        """Device identity for manifests: what AUTOPILOT_VERSION says."""
        return {"serial": self.serial.hex(), "uid": int.from_bytes(self.serial[:8], "little"),
                "firmware_version": ".".join(map(str, self.native.firmware_version)),
                "vendor_id": RAZOR_VID, "product_id": RAZOR_PID}
