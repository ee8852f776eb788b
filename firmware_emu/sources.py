"""Where the emulated board's samples come from: a simulation or a replayed recording.

Both answer ``take(until_usec, config)`` with the samples whose device time is at most
``until_usec`` (a ``Recording`` block), and ``next_time_usec()``, the time of the next one, so the
emulator can pace them at any speed.
"""

from __future__ import annotations

import numpy as np

from firmware_emu.motion import SCENARIOS, Scenario
from firmware_emu.sensor_model import SensorConfig, SensorModel, SensorSimulator
from protocol import Recording, RazorError


def _concat(a: Recording, b: Recording) -> Recording:
    return Recording(**{k: np.concatenate([getattr(a, k), getattr(b, k)])
                        for k in ("time_usec", "gyro", "accel", "mag", "temperature",
                                  "fields_updated", "truth_q")})


class SourceError(RazorError):
    """An unknown scenario or an unusable replay recording."""


def scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise SourceError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}") from None


# Board settings a scenario needs unless the user says otherwise. The thesis test uses a gyro
# range whose quantisation (0.0076 deg/s at 250 deg/s) stays far below its 0.05 deg/s noise, and no
# low-pass filter (its noise figures are per sample).
SCENARIO_PARAMS = {"thesis": {"IMU_GYRO_FSR": 250.0, "IMU_DLPF_HZ": 250.0}}


class SimSource:
    """Simulated motion through the MPU-9250 error model; runs for ever from device time 0."""

    kind = "sim"

    def __init__(self, scenario_name: str, model: SensorModel | None = None, seed: int = 0):
        self.scenario = scenario(scenario_name)
        self.model = model or (SensorModel.thesis() if scenario_name == "thesis" else SensorModel.mpu9250())
        self.seed = seed
        self.default_params = dict(SCENARIO_PARAMS.get(scenario_name, {}))
        self.restart()

    PREFETCH_S = 0.25  # samples are simulated in blocks of at least this much device time

    def restart(self, start_usec: int = 0) -> int:
        """Back to boot at device time start_usec: fresh sensor state (as after a power cycle),
        same seed. Returns the device time the clock starts from."""
        self._sim = SensorSimulator(self.scenario, self.model, self.seed)
        self._next = None
        self._start = start_usec
        self._ahead: Recording | None = None  # simulated, not yet taken
        self._period = None
        return start_usec

    def restart_schedule(self, now_usec: int, config: SensorConfig) -> None:
        """A sensor setting changed: samples simulated ahead are dropped and simulated again with
        it, at the same times when the rate is the same, else from one new period after now."""
        ahead, self._ahead = self._ahead, None
        if ahead is not None and len(ahead) and self._period == config.period_usec:
            self._next = int(ahead.time_usec[0])
        else:
            self._next = None
            self._start = now_usec

    def resume(self, now_usec: int) -> None:
        """The stream was switched on: a simulated sensor has been sampling all along."""

    @property
    def exhausted(self) -> bool:
        return False

    def next_time_usec(self, config: SensorConfig) -> int:
        if self._ahead is not None and len(self._ahead):
            return int(self._ahead.time_usec[0])
        if self._next is None:
            self._next = self._start + config.period_usec
        return self._next

    def take(self, until_usec: int, config: SensorConfig) -> Recording | None:
        """The samples due by device time until_usec. Small requests (an emulator pacing in real
        time) are served from blocks simulated PREFETCH_S ahead: one simulation call per block
        instead of per sample. A large request is simulated exactly as asked."""
        first = self.next_time_usec(config)
        if until_usec < first:
            return None
        ahead = self._ahead if self._ahead is not None and len(self._ahead) else None
        if ahead is None or int(ahead.time_usec[-1]) < until_usec:
            period = config.period_usec
            start = self._next if self._next is not None else first
            end = max(until_usec, start + int(self.PREFETCH_S * 1e6) - period)
            n = (end - start) // period + 1
            times = start + period * np.arange(n, dtype=np.int64)
            self._next = int(times[-1] + period)
            block = self._sim.sample(times, config)
            self._period = period
            ahead = block if ahead is None else _concat(ahead, block)
        stop = int(np.searchsorted(ahead.time_usec, until_usec, side="right"))
        out, self._ahead = ahead[:stop], ahead[stop:]
        return out if len(out) else None

    def pause(self) -> None:
        """The stream was switched off: the sensor goes on sampling."""

    def describe(self) -> dict:
        return {"kind": "sim", "scenario": self.scenario.name, "seed": self.seed}


class ReplaySource:
    """A recording played back with its own sample times (any tlog ``Recording.from_tlog`` reads)."""

    kind = "replay"

    def __init__(self, recording: Recording, path: str | None = None):
        if len(recording) == 0:
            raise SourceError(f"{path or 'recording'}: has no samples to replay")
        self.recording = recording
        self.path = path
        rate = recording.rate_hz
        self.default_params = {"IMU_ODR_HZ": float(round(rate)) if np.isfinite(rate) else 100.0}
        self.default_params.update({k: v for k, v in recording.meta.get("params", {}).items()
                                    if k in ("IMU_GYRO_FSR", "IMU_ACCEL_FSR", "IMU_DLPF_HZ",
                                             "MAG_ODR_HZ", "MAG_BITS")})
        self._i = 0

    def restart(self, start_usec: int = 0) -> int:
        """Back to the first sample, paused until the stream starts; the device clock starts just
        before the recording's first sample (its own time base)."""
        self._i = 0
        self._offset = None  # device time minus recorded time, once playing
        return int(self.recording.time_usec[0]) - 1

    def restart_schedule(self, now_usec: int, config: SensorConfig | None = None) -> None:
        """A replay keeps the recording's own sample times."""

    def resume(self, now_usec: int) -> None:
        """The stream was switched on: play on from where the replay paused, next sample now."""
        if not self.exhausted:
            self._offset = now_usec - int(self.recording.time_usec[self._i])

    def pause(self) -> None:
        self._offset = None

    @property
    def exhausted(self) -> bool:
        return self._i >= len(self.recording)

    def next_time_usec(self, config: SensorConfig | None = None) -> int | None:
        """Device time of the next sample, or None while paused or finished."""
        if self.exhausted or self._offset is None:
            return None
        return int(self.recording.time_usec[self._i]) + self._offset

    def take(self, until_usec: int, config: SensorConfig | None = None) -> Recording | None:
        """The recorded samples due by device time until_usec, with their recorded times."""
        if self.exhausted or self._offset is None:
            return None
        stop = int(np.searchsorted(self.recording.time_usec, until_usec - self._offset, side="right"))
        if stop <= self._i:
            return None
        block = self.recording[self._i:stop]
        self._i = stop
        return block

    def describe(self) -> dict:
        return {"kind": "replay", "path": self.path, "samples": len(self.recording),
                "rate_hz": self.recording.rate_hz}
