"""Sample accounting: every lost sample counted with its cause, from what the host can see.

Pure computation, fed one sample at a time (device time, host time and the link counters then) or a
read's worth at once (``add_samples``). The MPU-9250 samples on its own oscillator, so the sample
period is measured from the samples (from the nominal one, forgetting over PERIOD_WINDOW periods),
and a gap of k measured periods in device time is k - 1 lost samples, given the first cause that
holds: ``disconnected``; ``crc`` / ``sequence_gap`` (frames missing by sequence number);
``device_overflow`` (none missing: the board's buffer), less the ``device_sensor`` samples the
board's own count (SYS_STATUS ``errors_count2``) says its sensor never delivered. A reset the board
reports (``protocol.resets``) is ``watchdog_reset`` / ``brownout`` / ``device_reboot``, a stream
someone else turned off ``stream_stopped``. ``settle`` makes the total exact at the end from the
HEARTBEAT count of samples emitted. A recording of ``duration_usec`` holds
``ceil(duration / period - END_MARGIN)`` samples, summed over its rate segments (``set_rate``).
Every rule in full: docs/logging.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from protocol.jit import njit

from protocol.manifest import LOSS_CAUSES

WRAP = 2**32
MAX_GAP_RECORDS = 1_000  # gaps listed one by one in the manifest, all sessions together; any beyond are counted
PERIOD_WINDOW = 2_000  # sample periods: the measured period's time constant (20 s at 100 Hz)
MAX_FIT_GAP = 32  # sample periods: a longer gap is counted but does not measure the period
MIN_RATE_PERIODS = 100  # sample periods measured before the manifest reports the sample rate
MIN_FIT_SPREAD_USEC2 = 2.5e11  # the host times' variance (us^2) the clock fit needs: 1.7 s of samples
END_MARGIN = 0.25  # sample periods before the end: a sample due there is past it
RESET_BACK_USEC = 100_000  # after a reported reset, a sample this far back is its new run's first
_KEEP = 1.0 - 1.0 / PERIOD_WINDOW  # what one sample period keeps of the period's sums
_NO_TIMES = np.zeros(0, dtype=np.int64)
_PLAIN_RUN_MIN = 4  # samples left in a block for the compiled loop to be worth its call (a few us)


@dataclass
class LinkMarks:
    """Link counters at one moment: cumulative sequence losses, CRC errors and disconnections."""

    seq_lost: int = 0
    crc_errors: int = 0
    disconnects: int = 0


@dataclass
class Accounting:
    period_usec: int  # the nominal sample period (the board's IMU_ODR_HZ); the chip's is measured
    duration_usec: int | None = None  # device time to record from the first sample (None: no end)
    received: int = 0
    lost: dict = field(default_factory=lambda: {cause: 0 for cause in LOSS_CAUSES})
    duplicates: int = 0
    reboots: int = 0
    time_wraps: int = 0
    first_usec: int | None = None  # (after a reboot: where it would be on the board's new clock)
    last_usec: int | None = None
    last_host_usec: int | None = None
    gaps: list = field(default_factory=list)
    gaps_unlisted: int = 0  # this session's gaps beyond MAX_GAP_RECORDS: counted, not kept
    board_skipped: int = 0  # the board's count of stream samples its sensor skipped, unwrapped
    sensor_assigned: int = 0  # how many of them were moved to device_sensor
    after_end: int = 0  # the board's sample periods past the recording's end, to the latest seen: not recorded, not lost
    _last_slot: int = 0  # the last received sample's: sample periods since the first
    _end_slot: int | None = None  # the recording's last sample's, once a sample past the end came
    _period_fit: list = field(default_factory=lambda: [0.0, 0.0])  # decaying sums: device time, periods
    _after_usec: int | None = None  # the last of them received (device time)
    _skipped_raw: int | None = None  # its last SYS_STATUS errors_count2 (16 bits)
    _last_raw: int | None = None
    _wrap_offset: int = 0
    _marks: LinkMarks = field(default_factory=LinkMarks)
    _fit: list = field(default_factory=lambda: [0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # n, x0, y0, sx, sy, sxx, sxy
    _fit_done: list = field(default_factory=lambda: [0, 0.0, 0.0])  # the segments before: n, centred sxx, sxy
    _period: float = field(init=False, default=0.0)  # _period_fit's ratio, kept (asked for at every sample)
    _reset: object = None  # a BoardReset the board reported, for the first sample after it
    _restarted: bool = False  # the board's HEARTBEAT count went back: it rebooted (undated)
    _stream_off: bool = False  # the board's stream was off until asked again: the next gap is its

    def __post_init__(self):
        self._set_period()
        _plain_run(_NO_TIMES, _NO_TIMES, 0, np.zeros(8, np.int64), np.zeros(9))  # compiled (or loaded) now, not at a sample

    def _set_period(self) -> None:
        usec, periods = self._period_fit
        self._period = usec / periods if periods else float(self.period_usec)

    @property
    def sample_period_usec(self) -> float:
        """The chip's sample period in device time (us), as measured; the nominal one before."""
        return self._period

    @property
    def length(self) -> int | None:
        """The samples the recording holds, received or lost: exact once it has ended, until then
        the measured period's estimate."""
        if self.duration_usec is None:
            return None
        if self.last_usec is None:
            return math.ceil(self.duration_usec / self.sample_period_usec - END_MARGIN)
        return (self._end_slot if self._end_slot is not None else self._last_slot + self._before_end()) + 1

    @property
    def lost_total(self) -> int:
        return sum(self.lost.values())

    @property
    def ended(self) -> bool:
        """Every sample of the recording is received or counted lost: its last was received, or
        one past its end."""
        return (self.duration_usec is not None and self.last_usec is not None
                and (self.after_end > 0 or self._before_end() == 0))

    @property
    def logged_s(self) -> float:
        """Device time the samples span, the last one's period included: N samples, N periods."""
        if self.first_usec is None:
            return 0.0
        return (self.last_usec - self.first_usec + self.sample_period_usec) * 1e-6

    @property
    def left_s(self) -> float:
        """Device time still to come before the recording's end (all of it before the first sample;
        inf with no end)."""
        if self.duration_usec is None:
            return math.inf
        if self.last_usec is None:
            return self.duration_usec * 1e-6
        return max(self._end_usec() - self.last_usec, 0.0) * 1e-6

    def _end_usec(self) -> float:
        """Device time from which a sample is past the recording's end."""
        return self.first_usec + self.duration_usec - END_MARGIN * self.sample_period_usec

    def _before_end(self) -> int:
        """The recording's samples still to come after the last one received: the sample periods
        after it due before the end."""
        return max(0, math.ceil((self._end_usec() - self.last_usec) / self.sample_period_usec) - 1)

    def _slot(self, t: int) -> int:
        """The sample at device time t (not before the last received): sample periods since the first."""
        return self._last_slot + round((t - self.last_usec) / self.sample_period_usec)

    def unwrap(self, raw_usec: int) -> int:
        """Device time, with 32-bit wraps undone (a 64-bit clock passes unchanged)."""
        if (self._last_raw is not None and raw_usec < WRAP and self._last_raw < WRAP
                and self._last_raw - raw_usec > WRAP // 2):
            self._wrap_offset += WRAP
            self.time_wraps += 1
        self._last_raw = raw_usec
        return raw_usec + self._wrap_offset

    def add_samples(self, raw_usec: np.ndarray, host_usec: np.ndarray, seq_lost: np.ndarray,
                    crc_errors: np.ndarray, disconnects: int = 0, downtime: bool = False) -> np.ndarray:
        """Received samples in arrival order, as ``add`` takes them one by one (the link's
        cumulative counters as of each; downtime before the first): which are new (to be logged).

        A sample that is simply the next one (one period on, before the end, no wrap) is taken by
        the compiled ``_plain_run``, which does exactly what ``add`` does for it; any other goes
        through ``add``."""
        raw = np.asarray(raw_usec, dtype=np.int64)
        host = np.asarray(host_usec, dtype=np.int64)
        new = np.zeros(raw.size, dtype=bool)
        k = 0
        while k < raw.size:
            if (raw.size - k >= _PLAIN_RUN_MIN and not downtime and not self._stream_off and self._last_raw is not None
                    and self.last_usec is not None and self._fit[0]):
                j = self._plain(raw, host, k)
                if j > k:
                    new[k:j] = True
                    self._marks = LinkMarks(int(seq_lost[j - 1]), int(crc_errors[j - 1]), disconnects)
                    k = j
                    if k == raw.size:
                        break
            new[k] = self.add(int(raw[k]), int(host[k]), LinkMarks(int(seq_lost[k]), int(crc_errors[k]),
                                                                   disconnects), downtime=downtime)
            downtime = False
            k += 1
        return new

    def _plain(self, raw: np.ndarray, host: np.ndarray, k: int) -> int:
        """_plain_run from sample k on the accounting's state, which it moves on; returns the
        index of the first sample it did not take."""
        ints = np.array([self._last_raw, self._wrap_offset, self.last_usec, self._last_slot, self.received,
                         self.first_usec, -1 if self.duration_usec is None else self.duration_usec,
                         self._fit[0]], dtype=np.int64)
        floats = np.array([self._period, *self._period_fit, *self._fit[1:]], dtype=np.float64)
        j = _plain_run(raw, host, k, ints, floats)
        if j > k:
            (self._last_raw, self._wrap_offset, self.last_usec, self._last_slot, self.received,
             _, _, self._fit[0]) = ints.tolist()
            self._period, self._period_fit[0], self._period_fit[1], *self._fit[1:] = floats.tolist()
            self.last_host_usec = int(host[j - 1])
        return j

    def board_reset(self, reset) -> None:
        """The board reported a reset (a protocol.resets.BoardReset): the next sample that goes back
        in time is the first of its new run."""
        if self.last_usec is not None:
            self._reset = reset

    def board_restarted(self) -> None:
        """The board restarted without dating it (its HEARTBEAT count of samples went back): the
        next sample that goes back in time is the first of its new run."""
        if self.last_usec is not None:
            self._restarted = True

    def stream_off(self) -> None:
        """The board's stream was off (someone else stopped it) and is asked for again: the gap
        before the next sample is lost as ``stream_stopped``."""
        if self.last_usec is not None:
            self._stream_off = True

    def set_rate(self, period_usec: int) -> None:
        """The board's nominal sample period changed (IMU_ODR_HZ, by anyone): a new rate segment
        from the next sample on, its period measured again from the nominal one."""
        if period_usec != self.period_usec:
            self.period_usec = int(period_usec)
            self._period_fit = [0.0, 0.0]
            self._set_period()

    def device_per_host(self) -> float | None:
        """Device time per host time, the slope of the clock fit over the samples so far; None
        until it has two host times apart."""
        n, _, _, sx, sy, sxx, sxy = self._fit
        den = n * sxx - sx * sx
        if n < 2 or den <= 0:
            return None
        slope = (n * sxy - sx * sy) / den
        return slope if slope > 0 else None

    def _gap_host_times(self, prev: int, t: int, host_usec: int) -> tuple[int | None, int]:
        """A gap's host times: the tlog's stamps of the last sample before it and the first after
        it; where both came in one read (whose samples share its stamp), the start is the read's
        stamp less the gap's device time on the host's clock (by the clock fit's slope; before
        the fit, as it is)."""
        start = self.last_host_usec
        if start is None or start < host_usec:
            return start, host_usec
        rate = self.device_per_host() or 1.0
        return host_usec - max(1, round((t - prev) / rate)), host_usec

    def add(self, raw_usec: int, host_usec: int, marks: LinkMarks, downtime: bool = False) -> bool:
        """One received sample; False when it is a duplicate or out of order (not to be logged).
        downtime: the logger itself was not running before this sample (a resumed recording)."""
        reset = self._reset
        dated = (reset is not None and reset.uptime_usec is not None and self._last_raw is not None
                 and raw_usec + RESET_BACK_USEC < self._last_raw)
        if dated:
            t = self._after_reset(raw_usec, reset)
        else:
            t = self.unwrap(raw_usec)
        rebooted = dated or (self.last_usec is not None and (self.last_usec - t > 10_000_000  # back by 10 s
                                                             or (self._restarted and t < self.last_usec)))
        if rebooted and not dated:
            t = self._rebooted(raw_usec, host_usec)
        if rebooted or downtime:
            self._fit_segment()
        prev = self.last_usec
        if prev is None:
            self.first_usec = t
        else:
            if t <= prev:
                self.duplicates += 1
                return False
            step = max(1, round((t - prev) / self.sample_period_usec))  # sample periods since the last
            due = t if step == 1 else prev + step * self.sample_period_usec  # a gap: whole periods
            cause = reset.loss_cause if dated else "stream_stopped" if self._stream_off else None
            if self.duration_usec is not None and due >= self._end_usec():
                self._past_end(t, host_usec, marks, downtime, cause)
                return False
            if not rebooted:
                self._measure_period(t - prev, step)
            if step > 1:
                self._attribute(step - 1, marks, downtime, prev, t, host_usec, cause)
                self.first_usec += round(t - due)  # the chip's phase after it: the recording goes on in it
            self._last_slot += step
        self.last_usec = t
        self.last_host_usec = host_usec
        self._marks = marks
        self._stream_off = False
        self.received += 1
        self._fit_point(host_usec, t)
        return True

    def _after_reset(self, raw_usec: int, reset) -> int:
        """The first sample of a board's new run after a reset it dated: the new clock goes on from
        where the run before ended (its uptime, on the recording's device time). Returns this
        sample's device time."""
        self.reboots += 1
        self._reset = None
        self._restarted = False
        self._skipped_raw = None
        delta = reset.uptime_usec - self._last_raw
        if self._last_raw < WRAP:  # a 32-bit clock (or a 64-bit one not past 2^32 yet)
            delta %= WRAP
        end = self.last_usec + (delta if 0 <= delta < WRAP // 2 else 0)
        self._wrap_offset = end
        self._last_raw = raw_usec
        return raw_usec + end

    def _rebooted(self, raw_usec: int, host_usec: int) -> int:
        """The board restarted: its counters start again from zero, and the recording carries on
        on its new clock, this sample the next after the last (its device times moved onto it).
        Returns this sample's device time."""
        self.reboots += 1
        self._restarted = False
        self._skipped_raw = None
        self._wrap_offset = 0
        self._last_raw = raw_usec
        shift = raw_usec - round(self.sample_period_usec) - self.last_usec
        self.first_usec += shift
        self.last_usec += shift
        if self._after_usec is not None:
            self._after_usec += shift
        self._list_gap({"start_host_usec": self.last_host_usec, "end_host_usec": host_usec,
                        "cause": "device_reboot", "samples": None})
        return raw_usec

    def _measure_period(self, dt_usec: int, step: int) -> None:
        """Device time dt_usec over step sample periods, into the decaying sums; a gap whose
        count is in doubt (more than a quarter period off the grid) or long does not measure."""
        period = self.sample_period_usec
        if step > MAX_FIT_GAP or abs(dt_usec - step * period) > period / 4:
            return
        keep = _KEEP if step == 1 else _KEEP ** step
        fit = self._period_fit
        fit[0] = fit[0] * keep + dt_usec
        fit[1] = fit[1] * keep + step
        self._period = fit[0] / fit[1]

    def _past_end(self, t: int, host_usec: int, marks: LinkMarks, downtime: bool, cause: str | None = None) -> None:
        """A sample past the recording's end: the recording's own samples missing before the first
        of them are lost as in any gap; after_end counts the board's sample periods past the end
        up to the latest such sample, so those it emitted but the host never saw (an unplug past
        the end) are counted too, and each once."""
        slot = self._slot(t)
        if self._end_slot is None:
            before = self._before_end()
            if not self.after_end:
                before = min(before, slot - self._last_slot - 1)  # this one is past the end
                if before > 0:
                    self._attribute(before, marks, downtime, self.last_usec, t, host_usec, cause)
            self._end_slot = self._last_slot + before
        if self._after_usec is None or t > self._after_usec:
            self._after_usec = t
            self.after_end = max(self.after_end, slot - self._end_slot)

    def _attribute(self, missing: int, marks: LinkMarks, downtime: bool, prev: int, t: int,
                   host_usec: int, reset_cause: str | None = None) -> None:
        before = self._marks
        if reset_cause is not None:  # the board reset, or its stream was off (a reconnect with it is its doing)
            cause = reset_cause
            self.lost[cause] += missing
        elif downtime or marks.disconnects > before.disconnects:
            cause = "disconnected"
            self.lost[cause] += missing
        else:
            transport = min(missing, max(0, marks.seq_lost - before.seq_lost))
            link_cause = "crc" if marks.crc_errors > before.crc_errors else "sequence_gap"
            if transport:
                self.lost[link_cause] += transport
            self.lost["device_overflow"] += missing - transport
            # the board's part is overflow or its sensor: samples_lost tells them apart, by its counts
            cause = "device" if missing > transport else link_cause
        start_host, end_host = self._gap_host_times(prev, t, host_usec)
        self._list_gap({"start_device_s": prev * 1e-6, "end_device_s": t * 1e-6,
                        "start_host_usec": start_host, "end_host_usec": end_host,
                        "cause": cause, "samples": missing})

    def _list_gap(self, gap: dict) -> None:
        """Every gap in the samples goes into the manifest: from the last sample before it to the
        first after it; beyond MAX_GAP_RECORDS they are counted only (the logger lists that many in
        all, with the earlier sessions' and the link's own)."""
        if len(self.gaps) < MAX_GAP_RECORDS:
            self.gaps.append(gap)
        else:
            self.gaps_unlisted += 1

    def board_status(self, skipped_mod16: int) -> None:
        """The board's SYS_STATUS errors_count2: stream samples its sensor skipped since boot,
        modulo 2^16 (sent each second, so a difference is never more than that)."""
        if self._skipped_raw is not None:
            self.board_skipped += (int(skipped_mod16) - self._skipped_raw) % 65536
        self._skipped_raw = int(skipped_mod16)
        self._split_device_losses()

    def _split_device_losses(self) -> None:
        move = min(self.board_skipped - self.sensor_assigned, self.lost["device_overflow"])
        if move > 0:
            self.lost["device_overflow"] -= move
            self.lost["device_sensor"] += move
            self.sensor_assigned += move

    def new_link(self) -> None:
        """A new link's counters start from zero."""
        self._marks = LinkMarks()

    def settle(self, emitted: int, marks: LinkMarks) -> int:
        """Make the total exact with the device's own count of samples emitted. A positive
        difference (samples lost after the last received one leave no gap to see) goes to the
        transport causes or overflow; a negative one (gap time in which the device emitted
        nothing, e.g. its stream was off) is taken back from ``disconnected``, then overflow.
        Once the recording is whole (``ended``), a positive difference came past its end
        (after_end), and a negative one is first taken back from after_end (periods past the end
        in which the board emitted nothing: its stream stopping). Returns the difference."""
        extra = diff = emitted - self.received - self.lost_total + self.lost["stream_stopped"] - self.after_end
        if extra > 0 and self.ended:
            self.after_end += extra
        elif extra < 0 and self.ended:  # periods past the end in which the board emitted nothing
            take = min(-extra, self.after_end)
            self.after_end -= take
            extra += take
        elif extra > 0:
            before = self._marks
            transport = min(extra, max(0, marks.seq_lost - before.seq_lost))
            if transport:
                self.lost["crc" if marks.crc_errors > before.crc_errors else "sequence_gap"] += transport
            self.lost["device_overflow"] += extra - transport
        excess = -extra
        for cause in ("disconnected", "device_overflow", "sequence_gap", "crc"):
            take = min(max(excess, 0), self.lost[cause])
            self.lost[cause] -= take
            self._unlist(take, {"device_overflow": "device"}.get(cause, cause))
            excess -= take
        self._split_device_losses()
        return diff

    def _unlist(self, samples: int, cause: str) -> None:
        """Samples taken back from a cause by the board's count: from the latest gaps listed with
        it, so that the gap list and samples_lost agree."""
        for gap in reversed(self.gaps):
            if samples <= 0:
                return
            if gap["cause"] == cause and gap["samples"]:
                take = min(samples, gap["samples"])
                gap["samples"] -= take
                samples -= take

    def _fit_point(self, host_usec: int, device_usec: int) -> None:
        f = self._fit
        if f[0] == 0:
            f[1], f[2] = float(host_usec), float(device_usec)
        x, y = host_usec - f[1], device_usec - f[2]
        f[0] += 1
        f[3] += x
        f[4] += y
        f[5] += x * x
        f[6] += x * y

    def _fit_segment(self) -> None:
        """The clock fit starts a new segment: the samples after a board restarted, or after the
        logger was down (a resumed run, whose emulated board is another). Each segment has its own
        offset, and the rate is the slope they share (pooled least squares), never fitted across."""
        self._fit_done = self._fit_sums()
        self._fit = [0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]

    def _fit_sums(self) -> list:
        """n and the centred sums sxx, sxy of every segment, this one's included."""
        n, _, _, sx, sy, sxx, sxy = self._fit
        done = self._fit_done
        if not n:
            return list(done)
        return [done[0] + n, done[1] + sxx - sx * sx / n, done[2] + sxy - sx * sy / n]

    def clock(self) -> dict:
        """Device clock rate against the host's (least squares over every sample, each segment
        with its own offset: ``_fit_segment``), and the chip's sample rate in device time (the
        measured period), in Hz and against the nominal rate; each None until there is enough
        data (about a second of samples, MIN_RATE_PERIODS)."""
        n, sxx, sxy = self._fit_sums()
        rate = {"sample_rate_hz": None, "sample_rate_ppm": None}
        if self._period_fit[1] >= MIN_RATE_PERIODS:
            rate = {"sample_rate_hz": 1e6 / self.sample_period_usec,
                    "sample_rate_ppm": (self.period_usec / self.sample_period_usec - 1.0) * 1e6}
        if n < 100 or sxx <= 0 or sxx / n < MIN_FIT_SPREAD_USEC2:  # under about a second of data
            return {"device_rate_ppm": None, "samples": n, **rate}
        return {"device_rate_ppm": (sxy / sxx - 1.0) * 1e6, "samples": n, **rate}

    def state(self) -> dict:
        """What a resumed logger needs to carry on."""
        return {"period_usec": self.period_usec, "received": self.received, "lost": dict(self.lost),
                "duplicates": self.duplicates, "reboots": self.reboots, "time_wraps": self.time_wraps,
                "first_usec": self.first_usec, "last_usec": self.last_usec,
                "last_host_usec": self.last_host_usec,
                "last_raw": self._last_raw, "wrap_offset": self._wrap_offset,
                "board_skipped": self.board_skipped, "sensor_assigned": self.sensor_assigned,
                "skipped_raw": self._skipped_raw, "after_end": self.after_end,
                "last_slot": self._last_slot, "end_slot": self._end_slot,
                "period_fit": {"usec": self._period_fit[0], "periods": self._period_fit[1]},
                "clock_fit": {"segments": list(self._fit_done), "open": list(self._fit)}}

    @classmethod
    def from_state(cls, state: dict, duration_usec: int | None = None) -> "Accounting":
        """A state written before the period was measured (no period_fit) starts from the
        nominal period, its slots counted by it as they were then."""
        lost = {cause: 0 for cause in LOSS_CAUSES}
        lost.update(state["lost"])
        acc = cls(period_usec=int(state["period_usec"]), duration_usec=duration_usec,
                  received=int(state["received"]), after_end=int(state.get("after_end", 0)),
                  lost=lost, duplicates=int(state.get("duplicates", 0)),
                  board_skipped=int(state.get("board_skipped", 0)),
                  sensor_assigned=int(state.get("sensor_assigned", 0)),
                  reboots=int(state.get("reboots", 0)), time_wraps=int(state.get("time_wraps", 0)),
                  first_usec=state.get("first_usec"), last_usec=state.get("last_usec"),
                  last_host_usec=state.get("last_host_usec"))
        acc._last_raw = state.get("last_raw")
        acc._skipped_raw = state.get("skipped_raw")
        acc._wrap_offset = int(state.get("wrap_offset", 0))
        fit = state.get("period_fit", {"usec": 0.0, "periods": 0.0})
        acc._period_fit = [float(fit["usec"]), float(fit["periods"])]
        clock = state.get("clock_fit")  # (none before: the fit starts again)
        if clock is not None:
            done, fit = clock["segments"], clock["open"]
            acc._fit_done = [int(done[0]), float(done[1]), float(done[2])]
            acc._fit = [int(fit[0]), *(float(v) for v in fit[1:])]
        acc._set_period()
        if "last_slot" in state:
            acc._last_slot = int(state["last_slot"])
        elif acc.last_usec is not None:
            acc._last_slot = round((acc.last_usec - acc.first_usec) / acc.period_usec)
        acc._end_slot = state.get("end_slot")
        return acc


@njit(cache=True, nogil=True)
def _plain_run(raw, host, k, ints, floats):
    """Accounting.add for samples raw[k:], host[k:] while each is simply the next one: no 32-bit
    wrap, not back in time, one measured period after the last (not a gap), before the end. The
    same arithmetic in the same order as add, unwrap, _measure_period and _fit_point (so the same
    float64 results); returns the index of the first sample it leaves to add.

    ints: last_raw, wrap_offset, last_usec, last_slot, received, first_usec, duration_usec (-1:
    none), fit count; floats: period, the period's two decaying sums, the clock fit's x0, y0, sx,
    sy, sxx, sxy. Updated in place."""
    last_raw, offset, last, slot, received = ints[0], ints[1], ints[2], ints[3], ints[4]
    first, duration, n_fit = ints[5], ints[6], ints[7]
    period, p_usec, p_periods = floats[0], floats[1], floats[2]
    x0, y0, sx, sy, sxx, sxy = floats[3], floats[4], floats[5], floats[6], floats[7], floats[8]
    j = k
    while j < raw.size:
        r = raw[j]
        if r < WRAP and last_raw < WRAP and last_raw - r > WRAP // 2:
            break  # a wrap
        t = r + offset
        if t <= last:
            break  # a duplicate, out of order, a reboot
        if (t - last) / period >= 1.5:
            break  # a gap (round((t - last) / period) > 1)
        if duration >= 0 and t >= first + duration - END_MARGIN * period:
            break  # past the end
        dt = t - last
        if not abs(dt - period) > period / 4:
            p_usec = p_usec * _KEEP + dt
            p_periods = p_periods * _KEEP + 1
            period = p_usec / p_periods
        slot += 1
        last_raw = r
        last = t
        received += 1
        x = host[j] - x0
        y = t - y0
        n_fit += 1
        sx += x
        sy += y
        sxx += x * x
        sxy += x * y
        j += 1
    ints[0], ints[2], ints[3], ints[4], ints[7] = last_raw, last, slot, received, n_fit
    floats[0], floats[1], floats[2] = period, p_usec, p_periods
    floats[5], floats[6], floats[7], floats[8] = sx, sy, sxx, sxy
    return j
