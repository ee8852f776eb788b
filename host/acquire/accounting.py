"""Sample accounting: every lost sample counted with its cause, from what the host can see.

Pure computation, fed one sample at a time (device time, host time, and the link counters at that
moment). A gap of k sample periods in device time between two received samples is k - 1 lost
samples, attributed in this order:

- ``disconnected``: the port was gone (or the logger was not running) between the two;
- ``crc`` / ``sequence_gap``: frames missing by MAVLink sequence number between the two (the
  transport lost them): ``crc`` when the decoder saw CRC failures meanwhile, else ``sequence_gap``;
- ``device_overflow``: the rest, gaps in device time without missing frames: the board dropped
  them from its transmit buffer (the firmware sequences frames at send time and says so by
  STATUSTEXT);
- ``device_sensor``: of those device-side gaps, the samples the board's own count says its sensor
  never delivered (a failed I2C read, a FIFO overflow): SYS_STATUS ``errors_count2``, which the
  firmware sends each second, moves them from ``device_overflow``.

The firmware's HEARTBEAT ``custom_mode`` counts samples emitted since boot; ``settle`` uses it at
the end of a run to make the total exact (the samples lost after the last one received leave no gap
to see). A 32-bit device clock (naive firmware) is unwrapped on the fly.

A recording of ``duration_usec`` holds ``ceil(duration x rate)`` samples, received or lost, from
its first: the sample periods of device time below the first's plus that duration. The samples the
board emits past that end (while the stream stops) are neither recorded nor lost: ``after_end``
counts them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from protocol.manifest import LOSS_CAUSES

WRAP = 2**32
MAX_GAP_RECORDS = 1_000  # gaps listed one by one in the manifest, all sessions together; any beyond are counted


@dataclass
class LinkMarks:
    """Link counters at one moment: cumulative sequence losses, CRC errors and disconnections."""

    seq_lost: int = 0
    crc_errors: int = 0
    disconnects: int = 0


@dataclass
class Accounting:
    period_usec: int
    duration_usec: int | None = None  # device time to record from the first sample (None: no end)
    length: int | None = field(init=False)  # the samples the recording is to hold (received or lost)
    received: int = 0
    lost: dict = field(default_factory=lambda: {cause: 0 for cause in LOSS_CAUSES})
    duplicates: int = 0
    reboots: int = 0
    time_wraps: int = 0
    first_usec: int | None = None
    last_usec: int | None = None
    last_host_usec: int | None = None
    gaps: list = field(default_factory=list)
    gaps_unlisted: int = 0  # this session's gaps beyond MAX_GAP_RECORDS: counted, not kept
    board_skipped: int = 0  # the board's count of stream samples its sensor skipped, unwrapped
    sensor_assigned: int = 0  # how many of them were moved to device_sensor
    after_end: int = 0  # the board's sample periods past the recording's end, to the latest seen: not recorded, not lost
    _after_usec: int | None = None  # the last of them received (device time)
    _skipped_raw: int | None = None  # its last SYS_STATUS errors_count2 (16 bits)
    _last_raw: int | None = None
    _wrap_offset: int = 0
    _marks: LinkMarks = field(default_factory=LinkMarks)
    _fit: list = field(default_factory=lambda: [0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # n, x0, y0, sx, sy, sxx, sxy

    def __post_init__(self):
        self.length = None if self.duration_usec is None else -(-self.duration_usec // self.period_usec)

    @property
    def lost_total(self) -> int:
        return sum(self.lost.values())

    @property
    def ended(self) -> bool:
        """Every sample of the recording is received or counted lost: its last was received, or
        one past its end."""
        return (self.length is not None and self.last_usec is not None
                and (self.after_end > 0 or self._slot(self.last_usec) >= self.length - 1))

    @property
    def logged_s(self) -> float:
        """Device time the samples span, the last one's period included: N samples, N periods."""
        return 0.0 if self.first_usec is None else (self.last_usec - self.first_usec + self.period_usec) * 1e-6

    def _slot(self, t: int) -> int:
        """The sample at device time t: how many periods after the first."""
        return round((t - self.first_usec) / self.period_usec)

    def unwrap(self, raw_usec: int) -> int:
        """Device time, with 32-bit wraps undone (a 64-bit clock passes unchanged)."""
        if (self._last_raw is not None and raw_usec < WRAP and self._last_raw < WRAP
                and self._last_raw - raw_usec > WRAP // 2):
            self._wrap_offset += WRAP
            self.time_wraps += 1
        self._last_raw = raw_usec
        return raw_usec + self._wrap_offset

    def add(self, raw_usec: int, host_usec: int, marks: LinkMarks, downtime: bool = False) -> bool:
        """One received sample; False when it is a duplicate or out of order (not to be logged).
        downtime: the logger itself was not running before this sample (a resumed recording)."""
        t = self.unwrap(raw_usec)
        prev = self.last_usec
        rebooted = prev is not None and prev - t > 10_000_000  # device time went back by more than 10 s
        if rebooted:
            self.reboots += 1
            self._skipped_raw = None  # its counters start again from zero
            self._wrap_offset = 0
            self._last_raw = raw_usec
            t = raw_usec
            # the recording's sample count carries on across the reboot: the next slot, on the new clock
            self.first_usec = t - (self._slot(prev) + 1) * self.period_usec
            self._list_gap({"start_host_usec": self.last_host_usec, "end_host_usec": host_usec,
                            "cause": "device_reboot", "samples": None})
        if prev is not None and self.length is not None and self._slot(t) >= self.length:
            self._past_end(t, host_usec, marks, downtime)
            return False
        if prev is not None and not rebooted:
            if t <= prev:
                self.duplicates += 1
                return False
            missing = int(round((t - prev) / self.period_usec)) - 1
            if missing > 0:
                self._attribute(missing, marks, downtime, prev, t, host_usec)
        if self.first_usec is None:
            self.first_usec = t
        self.last_usec = t
        self.last_host_usec = host_usec
        self._marks = marks
        self.received += 1
        self._fit_point(host_usec, t)
        return True

    def _past_end(self, t: int, host_usec: int, marks: LinkMarks, downtime: bool) -> None:
        """A sample past the recording's end: the recording's own samples missing before the first
        of them are lost as in any gap; after_end counts the board's sample periods past the end
        up to the latest such sample, so those it emitted but the host never saw (an unplug past
        the end) are counted too, and each once."""
        if not self.after_end:
            missing = self.length - 1 - self._slot(self.last_usec)
            if missing > 0:
                self._attribute(missing, marks, downtime, self.last_usec, t, host_usec)
        if self._after_usec is None or t > self._after_usec:
            self._after_usec = t
            self.after_end = max(self.after_end, self._slot(t) - (self.length - 1))

    def _attribute(self, missing: int, marks: LinkMarks, downtime: bool, prev: int, t: int,
                   host_usec: int) -> None:
        before = self._marks
        if downtime or marks.disconnects > before.disconnects:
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
        self._list_gap({"start_device_s": prev * 1e-6, "end_device_s": t * 1e-6,
                        "start_host_usec": self.last_host_usec, "end_host_usec": host_usec,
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
        extra = diff = emitted - self.received - self.lost_total - self.after_end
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
            excess -= take
        self._split_device_losses()
        return diff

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

    def clock(self) -> dict:
        """Device clock rate against the host's (least squares over every sample)."""
        n, _, _, sx, sy, sxx, sxy = self._fit
        den = n * sxx - sx * sx
        if n < 100 or den <= 0 or sxx / max(n, 1) < 1e12:  # under about a second of data
            return {"device_rate_ppm": None, "samples": n}
        slope = (n * sxy - sx * sy) / den
        return {"device_rate_ppm": (slope - 1.0) * 1e6, "samples": n}

    def state(self) -> dict:
        """What a resumed logger needs to carry on."""
        return {"period_usec": self.period_usec, "received": self.received, "lost": dict(self.lost),
                "duplicates": self.duplicates, "reboots": self.reboots, "time_wraps": self.time_wraps,
                "first_usec": self.first_usec, "last_usec": self.last_usec,
                "last_host_usec": self.last_host_usec,
                "last_raw": self._last_raw, "wrap_offset": self._wrap_offset,
                "board_skipped": self.board_skipped, "sensor_assigned": self.sensor_assigned,
                "skipped_raw": self._skipped_raw, "after_end": self.after_end}

    @classmethod
    def from_state(cls, state: dict, duration_usec: int | None = None) -> "Accounting":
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
        return acc
