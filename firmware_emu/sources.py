"""Where the emulated chips' samples come from: a simulation, or a replayed recording.

A source feeds a ``NativeBoard``: when the board's run loop needs samples the chips are due to
take, ``fill(native, owed)`` gives the next block of them, at the times the chips' configuration
implies (the MPU-9250's sample grid, the AK8963's measurement grid), as physical quantities in each
chip's own axes. ``sync(native)`` is called before each run: a replay plays only while the
firmware streams.
"""

from __future__ import annotations

import numpy as np

from firmware_emu.motion import SCENARIOS, Scenario, scenario_for
from firmware_emu.native import IMU_INPUT, MAG_INPUT, OWED_IMU, OWED_MAG, ChipConfig, NativeBoard
from firmware_emu.sensor_model import SensorConfig, SensorModel, SensorSimulator
from protocol import Recording, RazorError, params as param_table, sensors
from protocol.recording import MAG_FIELDS

FILL_S = 2.0  # device time given per fill, at least FILL_MIN and at most FILL_MAX samples (the
FILL_MIN, FILL_MAX = 64, 1024  # chips' queues hold 4096 and 1024; a new configuration voids the rest)
AHEAD_FILLS = 16  # fills whose motion a simulation works out at once (sensor_model: the same values)
UT_PER_GAUSS = 100.0
MAG_WAIT_USEC = 300_000  # as long as the firmware holds its stream back for the AK8963 at boot
MAX_REPLAY_PPM = 20_000.0  # a recording further off its nominal rate is resampled instead


class SourceError(RazorError):
    """An unknown scenario or an unusable replay recording."""


def scenario(name: str, seed: int = 0) -> Scenario:
    try:
        return scenario_for(name, seed)
    except KeyError:
        raise SourceError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}") from None


# Board settings a sensor model needs unless the user says otherwise. The thesis's sensor (its
# section 5.1 test) uses a gyro range whose quantisation (0.0076 deg/s at 250 deg/s) stays far below
# its 0.05 deg/s noise, and the widest filter (184 Hz, above the 50 Hz Nyquist frequency of 100 Hz:
# no filtering, as its noise figures are per sample).
SENSOR_PARAMS = {"thesis": {"IMU_GYRO_FSR": 250.0, "IMU_DLPF_HZ": 184.0}}
SENSORS = ("mpu9250", "thesis")  # the sensor models by name; the thesis scenario's is "thesis"


def default_sensor(scenario_name: str) -> str:
    return "thesis" if scenario_name == "thesis" else "mpu9250"


def sensor_by_name(name: str) -> SensorModel:
    return SensorModel.thesis() if name == "thesis" else SensorModel.mpu9250()


def _count(period_usec: float) -> int:
    return min(max(round(FILL_S * 1e6 / period_usec), FILL_MIN), FILL_MAX)


def imu_rows(times_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, temp: np.ndarray) -> np.ndarray:
    """IMU_INPUT records from body-frame readings (turned into the MPU-9250's axes)."""
    rows = np.zeros(times_ns.size, IMU_INPUT)
    rows["time_ns"] = times_ns
    rows["gyro"] = sensors.body_to_chip(gyro, sensors.IMU_AXES)
    rows["accel"] = sensors.body_to_chip(accel, sensors.IMU_AXES)
    rows["temp_c"] = temp
    return rows


def mag_rows(times_ns: np.ndarray, field_gauss: np.ndarray) -> np.ndarray:
    """MAG_INPUT records from body-frame fields in gauss (into the AK8963's axes, in uT)."""
    rows = np.zeros(times_ns.size, MAG_INPUT)
    rows["time_ns"] = times_ns
    rows["field_ut"] = sensors.body_to_chip(field_gauss, sensors.MAG_AXES) * UT_PER_GAUSS
    return rows


class SimSource:
    """Simulated motion through the MPU-9250 error model; the sensors sample from power-on on,
    whether the firmware streams or not."""

    kind = "sim"

    def __init__(self, scenario_name: str, model: SensorModel | None = None, seed: int = 0,
                 sensor: str | None = None):
        """sensor: the name of the model's kind (SENSORS), which sets the board's defaults;
        model: that model, changed (default: the named one)."""
        self.scenario = scenario(scenario_name, seed)
        sensor = sensor or default_sensor(scenario_name)
        self.model = model or sensor_by_name(sensor)
        self.seed = seed
        self.default_params = dict(SENSOR_PARAMS.get(sensor, {}))
        self.simulator = SensorSimulator(self.scenario, self.model, seed)  # the sensors' signals, read by a firmware
        self._chip: ChipConfig | None = None
        self._cfg: SensorConfig | None = None

    def attach(self, native: NativeBoard) -> None:
        """A board is powered on with this source."""

    def sync(self, native: NativeBoard) -> None:
        """A simulated sensor samples all along."""

    def fill(self, native: NativeBoard, owed: int) -> None:
        """The next block of each chip's samples owed; their motion worked out AHEAD_FILLS blocks
        ahead on the chip's grid."""
        chip = native.chip_config()
        if chip != self._chip:
            self._chip, self._cfg = chip, SensorConfig.from_chip(chip)
        if owed & OWED_IMU:
            count = _count(chip.imu_period_usec)
            times = native.owed_times(OWED_IMU, count)
            ahead = lambda: native.owed_times(OWED_IMU, AHEAD_FILLS * count) * 1e-3  # noqa: E731
            block = self.simulator.imu(times * 1e-3, self._cfg, ahead=ahead)
            native.push_imu(imu_rows(times, block.gyro, block.accel, block.temperature))
        if owed & OWED_MAG:
            count = _count(chip.mag_period_usec)
            times = native.owed_times(OWED_MAG, count)
            ahead = lambda: native.owed_times(OWED_MAG, AHEAD_FILLS * count) * 1e-3  # noqa: E731
            native.push_mag(mag_rows(times, self.simulator.mag(times * 1e-3, ahead=ahead)))

    def describe(self) -> dict:
        return {"kind": "sim", "scenario": self.scenario.name, "seed": self.seed}


def _nearest_allowed(name: str, value: float) -> float:
    values = np.asarray(param_table.get(name).values, dtype=np.float64)
    return float(values[np.argmin(np.abs(values - value))])


def _smallest_range(name: str, peak: float, unit: float) -> float:
    """The smallest full scale (deg/s or g) that holds peak (rad/s or m/s^2, in units of `unit`)."""
    values = sorted(param_table.get(name).values)
    return float(next((v for v in values if v * unit > 1.02 * peak), values[-1]))


class ReplaySource:
    """A recording played back through the emulated chips (any tlog ``Recording.from_tlog`` reads).

    It plays while the firmware streams and waits while it does not, its samples on the chip's
    sample grid: a recording made at a rate the MPU-9250 can run at plays sample for sample (the
    device times are the emulated board's own, the spacing the recording's); another rate is
    resampled to the nearest rate the chip offers, each sample the latest recorded one. The chip
    measures what was recorded: at the recording's full scales (from its parameters, else the
    smallest that hold its largest values) the counts are the recorded ones.
    """

    kind = "replay"

    def __init__(self, recording: Recording, path: str | None = None):
        if len(recording) == 0:
            raise SourceError(f"{path or 'recording'}: has no samples to replay")
        self.recording = recording
        self.path = path
        rate = recording.rate_hz
        recorded = recording.meta.get("params", {})
        self.default_params = {"IMU_ODR_HZ": _nearest_allowed("IMU_ODR_HZ", rate if np.isfinite(rate) else 100.0),
                               "IMU_GYRO_FSR": _smallest_range("IMU_GYRO_FSR", np.abs(recording.gyro).max(),
                                                               np.radians(1.0)),
                               "IMU_ACCEL_FSR": _smallest_range("IMU_ACCEL_FSR", np.abs(recording.accel).max(),
                                                                sensors.STANDARD_GRAVITY)}
        for name in ("IMU_GYRO_FSR", "IMU_ACCEL_FSR", "IMU_DLPF_HZ", "MAG_ODR_HZ", "MAG_BITS"):
            if name in recorded:
                try:
                    self.default_params[name] = param_table.get(name).validate(recorded[name])
                except RazorError:
                    pass  # a setting this firmware does not offer: the board's choice stands
        # the chip plays the recording sample for sample: its clock runs at the recording's rate
        # (the mean of the sample steps, gaps left out)
        steps = np.diff(recording.time_usec).astype(np.float64)
        steady = steps[np.abs(steps - np.median(steps)) < 0.1 * np.median(steps)] if steps.size else steps
        rate = 1e6 / steady.mean() if steady.size else rate
        nominal = self.default_params["IMU_ODR_HZ"]
        self.chip_ppm = float(np.clip((rate / nominal - 1.0) * 1e6, -MAX_REPLAY_PPM, MAX_REPLAY_PPM)
                              if np.isfinite(rate) else 0.0)
        fresh = recording.fresh(MAG_FIELDS)
        self._mag_t = recording.time_usec[fresh]
        self._mag = recording.mag[fresh] * (0.01 if recording.mag_unit == "uT" else 1.0)
        self._i = 0  # the next recorded sample to play
        self._playing = False
        self._offset: int | None = None  # device time minus recorded time while playing
        self._ready_wait_from: int | None = None  # device time the stream began waiting for the AK8963

    @property
    def exhausted(self) -> bool:
        return self._i >= len(self.recording)

    def attach(self, native: NativeBoard) -> None:
        native.pause_source(True)  # nothing until the stream starts

    def sync(self, native: NativeBoard) -> None:
        if (native.streaming and not self._playing and not self.exhausted
                and native.chip_config().fifo_enabled and self._mag_ready(native)):  # the firmware reads the chip
            self._playing = True
            self._ready_wait_from = None
            native.pause_source(False)
            self._mag_before_play(native)
        elif not native.streaming and self._playing:
            self._playing = False
            self._offset = None  # on again later: the next sample is played at once
            native.pause_source(True)

    def fill(self, native: NativeBoard, owed: int) -> None:
        chip: ChipConfig = native.chip_config()
        rec = self.recording
        if self._offset is None:  # the first sample played goes where the chip takes its next
            first = native.owed_times(OWED_IMU, 1)[0] // 1000
            self._offset = int(first) - int(rec.time_usec[self._i])
        if owed & OWED_IMU:
            times = native.owed_times(OWED_IMU, _count(chip.imu_period_usec))
            at = times // 1000 - self._offset
            keep = at <= rec.time_usec[-1]
            # the recorded sample nearest each of the chip's (the recording's own times jitter)
            half = chip.imu_period_usec / 2
            index = np.maximum(np.searchsorted(rec.time_usec, at[keep] + half, side="right") - 1, self._i)
            if index.size:
                native.push_imu(imu_rows(times[keep], rec.gyro[index], rec.accel[index],
                                         rec.temperature[index]))
                self._i = int(index[-1]) + 1
            if not keep.all():
                # the recording is over: the magnetometer measures up to its last sample too,
                # whichever chip the board asked first, then both wait
                if chip.mag_measuring:
                    self._fill_mag(native, chip, until=int(times[keep][-1]) if keep.any() else native.now_ns)
                self._i = len(rec)
                self._playing = False
                native.pause_source(True)
        if owed & OWED_MAG:
            self._fill_mag(native, chip)

    def _mag_ready(self, native: NativeBoard) -> bool:
        """A recording with magnetometer readings starts once the AK8963 has measured (its first
        sample then carries a reading), or when the firmware stops waiting for it (it is missing)."""
        chip = native.chip_config()
        if not self._mag_t.size or (chip.mag_measuring and native.now_usec >= chip.mag_t0_usec + chip.mag_period_usec):
            return True
        if self._ready_wait_from is None:
            self._ready_wait_from = native.now_usec
        return native.now_usec - self._ready_wait_from >= MAG_WAIT_USEC

    def _mag_before_play(self, native: NativeBoard) -> None:
        """While the replay waited the AK8963 went on measuring: its latest measurement (the
        recording's first field), so that the stream starts with a reading, as on a board at rest."""
        chip = native.chip_config()
        period, now = chip.mag_period_usec, native.now_usec
        if not chip.mag_measuring or not period or now < chip.mag_t0_usec:
            return
        last = chip.mag_t0_usec + (now - chip.mag_t0_usec) // period * period
        field = self._mag[:1] if self._mag_t.size else np.zeros((1, 3))
        native.push_mag(mag_rows(np.array([round(last * 1e3)], dtype=np.int64), field))

    def _fill_mag(self, native: NativeBoard, chip: ChipConfig, until: int | None = None) -> None:
        """The next block of AK8963 measurements (those up to device time `until` in ns, if given):
        on its own grid, each the latest recorded reading."""
        period = chip.mag_period_usec
        count = _count(period)
        if until is not None:
            first = int(native.owed_times(OWED_MAG, 1)[0])
            count = int(np.clip((until - first) // (period * 1e3) + 1, 0, FILL_MAX))
        times = native.owed_times(OWED_MAG, count)
        if not times.size:
            return
        if self._mag_t.size:
            index = np.clip(np.searchsorted(self._mag_t, times // 1000 - self._offset, side="right") - 1,
                            0, self._mag_t.size - 1)
            field = self._mag[index]
        else:
            field = np.zeros((times.size, 3))
        native.push_mag(mag_rows(times, field))

    def describe(self) -> dict:
        return {"kind": "replay", "path": self.path, "samples": len(self.recording),
                "rate_hz": self.recording.rate_hz}
