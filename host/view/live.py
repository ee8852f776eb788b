"""The live viewer: the filter on every sample, the results to rerun, off the link's thread.

``LiveView`` is the observer of a ``LiveStream`` or of the ``Logger`` (``razor-log --view``). Its
``sample`` and ``link_state`` only put the sample in a queue, so the link (and the recording) never
waits for the filter or the viewer. A worker thread takes whatever has arrived, steps the filter
through each sample, and logs the block: every series at every sample, the 3D board at most
``draw_hz`` times a second. From each sample's arrival to its logging is measured (``latency_s``).
"""

from __future__ import annotations

import math
import queue
import threading
import time

import numpy as np

from host.view import scene
from protocol.recording import MAG_FIELDS

HEALTH_PERIOD_S = 0.5
MAX_BLOCK = 4096
LATENCY_KEEP = 1 << 20
RESTART_BACKWARDS_S = 1.0  # device time going back this far: the board restarted


class LiveView:
    def __init__(self, stream, make_filter, *, health=None, draw_hz: float = 50.0,
                 queue_size: int = 200_000):
        """stream: a rerun RecordingStream; make_filter(): a fresh per-sample filter (a filter's ``online()``);
        health(): the link's health (``link_health``), logged twice a second."""
        self.stream = stream
        self.make_filter = make_filter
        self.filter = make_filter()
        self.health = health
        self.draw_period_s = 1.0 / draw_hz
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name="razor-view", daemon=True)
        self.processed = 0  # samples through the filter (and logged)
        self.dropped = 0  # samples the viewer could not keep up with (the recording has them)
        self.filter_restarts = 0
        self.errors: list[str] = []
        self._latency = np.empty(LATENCY_KEEP)
        self._n_latency = 0
        self._last_t = None
        self._last_draw = -math.inf
        self._last_health = -math.inf
        self._rate_window: list = []  # (device time, samples) for the rate
        self.cpu_s = 0.0

    # --- called on the link's thread: never blocks, never raises ------------------------------

    def sample(self, msg, host_usec: int) -> None:
        try:
            self._queue.put_nowait((time.perf_counter(), msg.time_usec, host_usec,
                                    (msg.xgyro, msg.ygyro, msg.zgyro), (msg.xacc, msg.yacc, msg.zacc),
                                    (msg.xmag, msg.ymag, msg.zmag), msg.fields_updated))
        except queue.Full:
            self.dropped += 1

    def link_state(self, connected: bool) -> None:
        try:
            self._queue.put_nowait(("link", connected, time.time()))
        except queue.Full:
            pass

    # --- the worker ---------------------------------------------------------------------------

    def start(self) -> "LiveView":
        self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Log what is queued, then stop."""
        self._stop.set()
        self._thread.join(timeout)

    def latency_s(self) -> np.ndarray:
        return self._latency[:min(self._n_latency, LATENCY_KEEP)].copy()

    def _work(self) -> None:
        cpu0 = time.thread_time()
        while True:
            try:
                items = [self._queue.get(timeout=0.05)]
            except queue.Empty:
                if self._stop.is_set():
                    break
                self._log_health(time.perf_counter())
                continue
            while len(items) < MAX_BLOCK:
                try:
                    items.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            try:
                self._handle(items)
            except Exception as exc:  # the viewer's trouble is reported, never fatal to the run
                if len(self.errors) < 20:
                    self.errors.append(f"{type(exc).__name__}: {exc}")
            self.cpu_s = time.thread_time() - cpu0
        self.cpu_s = time.thread_time() - cpu0

    def _handle(self, items) -> None:
        samples = []
        for item in items:
            if item[0] == "link":
                self._flush(samples)
                samples = []
                connected, wall = item[1], item[2]
                t = self._last_t or 0.0
                scene.log_event(self.stream, t, "port back: reconnected" if connected else
                                "port lost: disconnected (waiting for it to come back)",
                                "INFO" if connected else "WARN", host_s=wall)
                health = self.health() if self.health else {"connected": int(connected)}
                scene.log_link(self.stream, t, {**health, "connected": int(connected)}, host_s=wall)
            else:
                samples.append(item)
        self._flush(samples)

    def _flush(self, samples) -> None:
        if not samples:
            return
        n = len(samples)
        arrival = np.array([s[0] for s in samples])
        t = np.array([s[1] for s in samples], dtype=np.float64) * 1e-6
        host = np.array([s[2] for s in samples], dtype=np.float64) * 1e-6
        gyro = np.array([s[3] for s in samples], dtype=np.float64)
        accel = np.array([s[4] for s in samples], dtype=np.float64)
        mag = np.array([s[5] for s in samples], dtype=np.float64)
        fresh = (np.array([s[6] for s in samples]) & MAG_FIELDS) == MAG_FIELDS
        q = np.empty((n, 4))
        bias = np.empty((n, 3))
        nis = np.empty(n)
        for i in range(n):
            if self._last_t is not None and t[i] < self._last_t - RESTART_BACKWARDS_S:
                self.filter = self.make_filter()
                self.filter_restarts += 1
                scene.log_event(self.stream, t[i], "device time went back: the board restarted; "
                                "filter restarted", "WARN", host_s=host[i])
            self._last_t = t[i]
            r = self.filter.step(t[i], gyro[i], accel[i], mag[i], fresh[i])
            q[i], bias[i], nis[i] = r.q, r.bias, r.nis
        now = time.perf_counter()
        draw = np.empty(0, dtype=np.int64)
        if now - self._last_draw >= self.draw_period_s:
            draw = np.array([n - 1])
            self._last_draw = now
        scene.log_block(self.stream, scene.Block(t, gyro, accel, mag, fresh, q, bias, nis,
                                                 host_s=host, board_rows=draw))
        done = time.perf_counter()
        k = self._n_latency % LATENCY_KEEP
        take = min(n, LATENCY_KEEP - k)
        self._latency[k:k + take] = done - arrival[:take]
        self._n_latency += n
        self.processed += n
        self._rate_window.append((t[-1], n))
        self._log_health(done, host[-1])

    def _log_health(self, now: float, host_s: float | None = None) -> None:
        if now - self._last_health < HEALTH_PERIOD_S or self._last_t is None:
            return
        self._last_health = now
        window = self._rate_window
        rate = None
        if len(window) >= 2:
            span = window[-1][0] - window[0][0]
            rate = sum(c for _, c in window[1:]) / span if span > 0 else None
        self._rate_window = window[-1:]
        health = dict(self.health()) if self.health else {}
        health["rate_hz"] = rate
        scene.log_link(self.stream, self._last_t, health, host_s=host_s or time.time())
