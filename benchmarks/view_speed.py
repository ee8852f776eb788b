"""razor-view's speed: playback of a 10-minute recording, and live viewing of the emulated board at
100 Hz and 1 kHz, each beside the obvious alternative in the same run: logging sample by sample
with ``rr.log`` (as a MAVProxy-style ground station handles each message as it comes).

    python benchmarks/view_speed.py [--seconds 20] [--repeat 3]

Playback: the filter (razor-view's default, the MEKF) over the whole recording, then every entity logged in columns
(``send_columns``) to an .rrd; the alternative logs the same entities one sample at a time.
Live: the emulated board behind its pty at real time, our LiveStream feeding either our LiveView
(a worker thread, the filter on every sample, blocks of samples logged in columns, the 3D board
redrawn at most 50 times a second) or the per-sample alternative on the link's thread. Latency is
from a sample's arrival (the link's callback) to the return of the logging call; CPU is this
process's (link, filter, rerun's threads; the emulator runs in its own process).

The figures and their goals: docs/benchmarks.md.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import rerun as rr  # noqa: E402

from firmware_emu.simulate import simulate  # noqa: E402
from host.acquire.emulated import EmulatorProcess  # noqa: E402
from host.acquire.stream import LiveStream  # noqa: E402
from host.ahrs import DEFAULT_FILTER, FILTERS  # noqa: E402
from host.ahrs.quaternion import to_euler  # noqa: E402
from host.view import scene  # noqa: E402
from host.view.live import LiveView  # noqa: E402
from protocol.recording import MAG_FIELDS  # noqa: E402

FILTER = FILTERS[DEFAULT_FILTER]  # what razor-view runs without --filter: the MEKF


def stream_to(path, live):
    s = rr.RecordingStream("razor-view-bench", batcher_config=rr.ChunkBatcherConfig.LOW_LATENCY()
                           if live else rr.ChunkBatcherConfig.DEFAULT())
    s.save(path)
    return s


def per_sample(s, t, gyro, accel, mag, fresh, q, bias, nis):
    """The alternative: every entity of one sample by rr.log."""
    s.set_time(scene.TIMELINE, duration=t)
    if np.isfinite(q).all():
        s.log(scene.BOARD, rr.Transform3D(quaternion=rr.Quaternion(xyzw=q[[1, 2, 3, 0]])))
        e = np.degrees(to_euler(q))
        for i, a in enumerate(scene.ANGLES):
            s.log(f"attitude/{a}/estimate", rr.Scalars(e[i]))
    s.log("imu/gyro", rr.Scalars(np.degrees(gyro)))
    s.log("imu/accel", rr.Scalars(accel))
    if fresh:
        s.log("imu/mag", rr.Scalars(mag))
    s.log("filter/bias", rr.Scalars(np.degrees(bias)))
    if np.isfinite(nis):
        s.log("filter/nis", rr.Scalars(nis))


def playback(tmp, rate_hz, naive):
    rec, _ = simulate("vehicle", 600.0, seed=1, params={"IMU_ODR_HZ": float(rate_hz)})
    mag = rec.mag
    out = {}
    t0 = time.perf_counter()
    est = FILTER.run(rec)
    s = stream_to(os.path.join(tmp, "cols.rrd"), live=False)
    scene.setup(s, truth=True)
    scene.log_block(s, scene.Block(rec.t_s, rec.gyro, rec.accel, mag, rec.fresh(MAG_FIELDS), est.q,
                                   est.bias, est.nis, truth_q=rec.truth_q))
    s.flush()
    out["columns_s"] = time.perf_counter() - t0
    s.disconnect()
    if naive:
        t0 = time.perf_counter()
        est = FILTER.run(rec)
        s = stream_to(os.path.join(tmp, "naive.rrd"), live=False)
        scene.setup(s, truth=True)
        fresh = rec.fresh(MAG_FIELDS)
        for i in range(len(rec)):
            per_sample(s, rec.t_s[i], rec.gyro[i], rec.accel[i], mag[i], fresh[i], est.q[i], est.bias[i],
                       est.nis[i])
        s.flush()
        out["per_sample_s"] = time.perf_counter() - t0
        s.disconnect()
    return len(rec), out


class PerSampleView:
    """The alternative live consumer: filter and rr.log on the link's thread, sample by sample."""

    def __init__(self, s):
        self.s, self.filter, self.lat, self.processed = s, FILTER.online(), [], 0

    def sample(self, msg, host_usec):
        t = time.perf_counter()
        g = np.array([msg.xgyro, msg.ygyro, msg.zgyro])
        a = np.array([msg.xacc, msg.yacc, msg.zacc])
        m = np.array([msg.xmag, msg.ymag, msg.zmag])
        fresh = (msg.fields_updated & MAG_FIELDS) == MAG_FIELDS
        r = self.filter.step(msg.time_usec * 1e-6, g, a, m, fresh)
        per_sample(self.s, msg.time_usec * 1e-6, g, a, m, fresh, r.q, r.bias, r.nis)
        self.lat.append(time.perf_counter() - t)
        self.processed += 1

    def link_state(self, connected):
        pass


def live(tmp, rate_hz, seconds, kind):
    emulator = EmulatorProcess("vehicle", "1", None, 0)
    try:
        s = stream_to(os.path.join(tmp, f"live-{kind}.rrd"), live=True)
        scene.setup(s, truth=False)
        view = LiveView(s, FILTER.online) if kind == "ours" else PerSampleView(s)
        stream = LiveStream(emulator.port, view, params=(("IMU_ODR_HZ", float(rate_hz)),))
        if kind == "ours":
            view.health = stream.health
            view.start()
        stream.start()
        time.sleep(1.0)  # settle: the board's first burst, the viewer's first blocks
        cpu0, wall0, n0 = time.process_time(), time.perf_counter(), stream.health()["samples"]
        time.sleep(seconds)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        n = stream.health()["samples"] - n0
        stream.stop()
        if kind == "ours":
            view.stop()
            lat = view.latency_s()
        else:
            lat = np.array(view.lat)
        health = stream.health()
        s.flush()
        s.disconnect()
    finally:
        emulator.stop()
    return {"cpu_share": cpu / wall, "rate": n / wall, "p50_ms": np.percentile(lat, 50) * 1e3,
            "p99_ms": np.percentile(lat, 99) * 1e3, "all_filtered": view.processed == health["samples"],
            "lost": health["samples_lost"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    FILTER.compile_seconds("run")
    FILTER.compile_seconds("step")
    with tempfile.TemporaryDirectory() as tmp:
        print("playback of a 10-minute recording (filter + logging to .rrd), median of "
              f"{args.repeat}:")
        for rate, naive in ((100, True), (1000, False)):
            runs = [playback(tmp, rate, naive) for _ in range(args.repeat)]
            n = runs[0][0]
            cols = np.median([r[1]["columns_s"] for r in runs])
            line = f"  {rate:5d} Hz, {n:,} samples: columns {cols:.2f} s"
            if naive:
                per = np.median([r[1]["per_sample_s"] for r in runs])
                line += f"; per-sample rr.log {per:.2f} s ({per / cols:.0f}x slower)"
            print(line, flush=True)
        print(f"live from the emulated board, {args.seconds:g} s each, median of {args.repeat}:")
        for rate in (100, 1000):
            for kind in ("ours", "per-sample"):
                runs = [live(tmp, rate, args.seconds, kind) for _ in range(args.repeat)]
                med = {k: float(np.median([r[k] for r in runs])) for k in ("cpu_share", "rate", "p50_ms", "p99_ms")}
                print(f"  {rate:5d} Hz {kind:10s}: {med['rate']:7.1f} samples/s, latency p50 "
                      f"{med['p50_ms']:.2f} ms, p99 {med['p99_ms']:.2f} ms, CPU {100 * med['cpu_share']:.0f} % "
                      f"of one core, filter on every sample: {all(r['all_filtered'] for r in runs)}, "
                      f"lost {[r['lost'] for r in runs]}", flush=True)


if __name__ == "__main__":
    threading.current_thread().name = "bench"
    main()
