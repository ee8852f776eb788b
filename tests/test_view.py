"""razor-view and razor-log --view, headless: saved .rrd files read back with rerun's own reader."""

import json
import math
import os
import subprocess
import threading
import time
from collections import defaultdict

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
import rerun.chunk
from pymavlink.dialects.v20 import common as mavlink

from helpers import script
from host.acquire.emulated import EmulatorProcess
from host.acquire.logger import Logger, LogSettings
from host.ahrs.mekf import MEKF
from host.ahrs.thesis_ekf import THESIS_EKF
from host.ahrs.quaternion import to_euler
from host.ahrs.settings import MekfSettings
from host.view import scene
from host.view.live import LiveView
from protocol import Recording
from protocol.recording import IMU_FIELDS, MAG_FIELDS
from protocol.sensors import GYRO_DLPF_DELAY_S

ESTIMATE_PATHS = ["/world/board", "/attitude/roll/estimate", "/attitude/pitch/estimate",
                  "/attitude/heading/estimate", "/imu/gyro", "/imu/accel", "/imu/mag", "/filter/bias",
                  "/filter/nis", "/world/board/box", "/world/board/axes", "/link/rate_hz"]


def read_rrd(path):
    """entity -> (device time s, values (rows, k)) for the time series; statics; blueprint count."""
    rows = defaultdict(lambda: ([], []))
    static = set()
    reader = rerun.chunk.RrdReader(str(path))
    for chunk in reader.stream():
        entity = chunk.entity_path
        if chunk.is_static:
            static.add(entity)
            continue
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n and not n.startswith("rerun.")]
        t = batch.column(scene.TIMELINE).cast(pa.int64()).to_numpy() * 1e-9
        if entity == "/link/events":
            values = [v[0] for v in batch.column("TextLog:text").to_pylist()]
        else:
            name = next(n for n in names if n.endswith((":quaternion", ":scalars")))
            flat = batch.column(name).flatten()  # one instance per row
            if pa.types.is_fixed_size_list(flat.type):
                flat = flat.flatten()
            values = list(np.asarray(flat.to_numpy(zero_copy_only=False), np.float64).reshape(len(t), -1))
        rows[entity][0].extend(t)
        rows[entity][1].extend(values)
    out = {}
    for entity, (t, v) in rows.items():
        order = np.argsort(t, kind="stable")
        t = np.asarray(t)[order]
        out[entity] = (t, [v[i] for i in order] if entity == "/link/events" else np.asarray(v)[order])
    return out, static, len(reader.blueprints())


def run(args, env=None, timeout=240, cwd=None):
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd)


def headless_env():
    env = dict(os.environ)
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


@pytest.fixture(scope="module")
def thesis_rec(tmp_path_factory):
    path = tmp_path_factory.mktemp("view") / "thesis.tlog"
    proc = run(script("razor-sim") + ["--scenario", "thesis", "--seconds", "60", "--seed", "3", "--out", str(path)])
    assert proc.returncode == 0, proc.stderr
    return path


def test_playback_logs_every_sample_as_the_filter_computed_it(thesis_rec, tmp_path):
    out = tmp_path / "play.rrd"
    proc = run(script("razor-view") + [str(thesis_rec), "--save", str(out)])
    assert proc.returncode == 0, proc.stderr
    data, static, blueprints = read_rrd(out)
    assert blueprints == 1
    assert {"/world", "/world/board/box", "/world/truth/box"} <= static
    rec = Recording.from_tlog(thesis_rec)
    n = len(rec)
    for path in ESTIMATE_PATHS + ["/world/truth", "/attitude/roll/truth"]:
        assert path in data or path in static, path
    # the board's orientation is the batch filter's output (the default filter, the MEKF), sample by
    # sample (float32 on disk), with razor-sim's field and the gyro delay of the recording's low-pass
    delay = GYRO_DLPF_DELAY_S[rec.meta["params"]["IMU_DLPF_HZ"]]
    est = MEKF.run(rec, MekfSettings(declination_rad=math.radians(5.0), gyro_delay_s=delay))
    t, q_xyzw = data["/world/board"]
    assert len(t) == n
    np.testing.assert_allclose(t, rec.t_s, atol=1e-6)
    np.testing.assert_allclose(q_xyzw[:, [3, 0, 1, 2]], est.q, atol=2e-7)
    t, roll = data["/attitude/roll/estimate"]
    np.testing.assert_allclose(roll[:, 0], np.degrees(to_euler(est.q)[:, 0]), atol=1e-9)
    _, truth = data["/world/truth"]
    np.testing.assert_allclose(truth[:, [3, 0, 1, 2]], rec.truth_q, atol=2e-7)
    assert len(data["/imu/mag"][0]) == int(rec.fresh(MAG_FIELDS).sum())
    assert len(data["/filter/nis"][0]) == int(np.isfinite(est.nis).sum())
    np.testing.assert_allclose(data["/imu/gyro"][1], np.degrees(rec.gyro), rtol=1e-12)
    rate = data["/link/rate_hz"][1][:, 0]
    assert np.median(rate) == 100


def test_playback_without_a_display_falls_back_to_a_file(thesis_rec, tmp_path):
    proc = run(script("razor-view") + [str(thesis_rec), "--seconds", "5"], env=headless_env(),
               cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "no display" in proc.stderr and "thesis.rrd" in proc.stderr
    beside = os.path.splitext(str(thesis_rec))[0] + ".rrd"  # beside the recording, not in the cwd
    data, _, _ = read_rrd(beside)
    assert not list(tmp_path.glob("*.rrd"))
    assert len(data["/world/board"][0]) == 500  # the first 5 s at 100 Hz: 500 samples, as razor-log's


def test_log_view_streams_what_it_records(tmp_path):
    """razor-log --view: the viewer gets every recorded sample, the board drawn with the same
    quaternions as the batch filter over the finished tlog."""
    base = tmp_path / "lv"
    proc = run(script("razor-log") + ["--scenario", "thesis", "--seconds", "12", "--speed", "3",
                                      "--view", "--out", str(base)], env=headless_env())
    assert proc.returncode == 0, proc.stderr
    assert f"saving to {base}.rrd" in proc.stderr
    rec = Recording.from_tlog(f"{base}.tlog")
    data, _, _ = read_rrd(f"{base}.rrd")
    t, roll = data["/attitude/roll/estimate"]
    assert len(t) == len(rec)  # every sample through the filter
    np.testing.assert_allclose(t, rec.t_s, atol=1e-6)
    manifest = json.load(open(f"{base}.json"))
    declination = manifest["emulator"]["sensor_model"]["earth_field"]["declination_deg"]
    assert f"declination {declination:g} deg" in proc.stderr  # the emulator's field, as razor-view takes it
    est = MEKF.run(rec, MekfSettings(declination_rad=math.radians(declination)))  # the default filter
    np.testing.assert_allclose(roll[:, 0], np.degrees(to_euler(est.q)[:, 0]), atol=1e-6)
    tb, qb = data["/world/board"]
    assert 10 < len(tb) < len(rec)  # the drawing is decimated, not the filter
    rows = np.searchsorted(rec.t_s, tb - 1e-6)
    np.testing.assert_allclose(rec.t_s[rows], tb, atol=1e-6)
    np.testing.assert_allclose(qb[:, [3, 0, 1, 2]], est.q[rows], atol=1e-6)


def test_live_view_shows_a_lost_port_and_carries_on(tmp_path):
    out, stats = tmp_path / "unplug.rrd", tmp_path / "stats.json"
    proc = run(script("razor-view") + ["--scenario", "stationary", "--faults", "unplug=3s/1.5s",
                                       "--seconds", "7", "--save", str(out), "--stats", str(stats)])
    assert proc.returncode == 0, proc.stderr
    s = json.load(open(stats))
    assert s["reconnects"] >= 1 and s["lost_by_cause"]["disconnected"] > 0
    assert s["processed"] == s["samples"] > 300 and s["dropped_by_viewer"] == 0
    assert s["latency"]["samples"] == s["processed"]
    data, _, _ = read_rrd(out)
    t_events, events = data["/link/events"]
    lost = [t for t, e in zip(t_events, events) if "disconnected" in e]
    back = [t for t, e in zip(t_events, events) if "reconnected" in e]
    assert lost and back
    t, _ = data["/attitude/roll/estimate"]
    assert len(t) == s["processed"]
    assert (t > back[0] + 0.5).sum() > 50  # samples keep coming after the port returns
    gap = np.diff(t).max()
    # a gap in the series: the 1.5 s unplugged less the 1.28 s the board's ring (128 samples) holds
    assert 0.1 < gap < 0.5
    t_conn, connected = data["/link/connected"]
    down, up = np.flatnonzero(connected[:, 0] == 0), np.flatnonzero(connected[:, 0] == 1)
    assert down.size and up.max() > down.min()  # shown down, then up again


def _imu(t_usec, fields=IMU_FIELDS):
    return mavlink.MAVLink_highres_imu_message(t_usec, 0.0, 0.0, -9.81, 0.001, 0.0, 0.0, 0.2, 0.0, 0.4,
                                               0, 0, 0, 25.0, fields, 0)


def test_live_view_restarts_the_filter_when_the_board_restarts(tmp_path):
    stream = rr.RecordingStream("razor-view-test")
    stream.save(str(tmp_path / "restart.rrd"))
    view = LiveView(stream, lambda: THESIS_EKF.online()).start()
    for k in range(200):
        view.sample(_imu(5_000_000 + k * 10_000), 0)
    time.sleep(0.3)
    for k in range(100):  # device time starts again near zero: the board rebooted
        view.sample(_imu(10_000 + k * 10_000), 0)
    view.stop(timeout=120)  # all of it logged, however loaded the machine (the filter may compile first)
    stream.flush()
    stream.disconnect()
    assert view.processed == 300 and view.filter_restarts == 1 and not view.errors
    data, _, _ = read_rrd(tmp_path / "restart.rrd")
    assert any("restarted" in e for e in data["/link/events"][1])
    t, _ = data["/attitude/roll/estimate"]
    assert len(t) == 300


class Hostile:
    """An observer that fails on every call: the recording must not notice."""

    calls = 0

    def sample(self, msg, host_usec):
        Hostile.calls += 1
        raise RuntimeError("viewer crashed")

    def link_state(self, connected):
        raise RuntimeError("viewer crashed")


def test_logger_recording_does_not_depend_on_its_observer(tmp_path):
    emulator = EmulatorProcess("stationary", "5", None, 0)
    try:
        settings = LogSettings(out_base=str(tmp_path / "obs"), duration_s=5.0)
        logger = Logger(emulator.port, settings, observer=Hostile())
        manifest = logger.run()
    finally:
        emulator.stop()
    assert manifest["complete"] and manifest["samples_lost"]["total"] == 0
    rec = Recording.from_tlog(settings.tlog)
    assert len(rec) == manifest["samples_received"] == Hostile.calls == logger.observer_errors


@pytest.mark.parametrize("argv, message", [
    (["missing.tlog", "--save", "x.rrd"], "missing.tlog"),
    (["NOTES", "--save", "x.rrd"], "not a tlog"),
    (["--port", "/dev/razor-nonexistent", "--save", "x.rrd"], "no such port"),
    (["THESIS", "--save", "no-such-folder/x.rrd"], "does not exist"),
    (["THESIS", "--save", "x.txt"], ".rrd"),
    (["THESIS", "--port", "/dev/ttyACM0"], "one source"),
    (["THESIS", "--params", "missing.toml", "--save", "x.rrd"], "missing.toml"),
    (["--scenario", "nowhere", "--save", "x.rrd"], "nowhere"),
    (["THESIS", "--bind", "0.0.0.0"], "--bind is for --serve"),
    (["THESIS", "--serve", "--bind", "localhost:80"], "give an IP address"),
])
def test_bad_input_gets_one_line(argv, message, thesis_rec, tmp_path):
    """The error, first and alone: no note of what would have been (no --params, the declination)."""
    (tmp_path / "notes.txt").write_text("not a recording\n")
    argv = [{"THESIS": str(thesis_rec), "NOTES": "notes.txt"}.get(a, a) for a in argv]
    proc = run(script("razor-view") + argv, cwd=tmp_path, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("razor-view: error:") and message in lines[0], proc.stderr


def _listening_on(port: int) -> list[str]:
    """The local addresses that listen on TCP port, from /proc/net/tcp and tcp6 (hex, as the
    kernel writes them: 0100007F is 127.0.0.1)."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                address, hex_port = local.split(":")
                if int(hex_port, 16) == port and state == "0A":  # LISTEN
                    found.append(address)
    return found


LOOPBACK = {"0100007F", "00000000000000000000000001000000"}  # 127.0.0.1, ::1


@pytest.mark.xdist_group("rerun_ports")  # rerun's fixed ports: one test at a time holds them (--dist loadgroup)
@pytest.mark.skipif(not os.path.exists("/proc/net/tcp"), reason="reads the listening sockets from /proc/net")
def test_serve_offers_the_recording_to_this_machine_only_and_its_server_ends_with_it(thesis_rec, tmp_path):
    """razor-view --serve: rerun's server listens on the loopback address only, the web viewer's
    page is served, the whole recording is in the server for a viewer that connects late (read
    back over gRPC by rerun's own client), and Ctrl-C ends the server with razor-view."""
    import signal
    import socket
    import urllib.request

    from host.view.sink import GRPC_PORT, WEB_PORT, _viewer_binary

    if _listening_on(GRPC_PORT) or _listening_on(WEB_PORT):
        pytest.skip("rerun's ports 9090 and 9876 are taken here (another razor-view --serve?)")
    view = subprocess.Popen(script("razor-view") + [str(thesis_rec), "--serve"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        while not any("serving; Ctrl-C" in l for l in lines):
            line = view.stderr.readline()
            assert line, f"razor-view ended: {''.join(lines)}"
            lines.append(line)
        assert any("web viewer at http://127.0.0.1:9090/?url=rerun+http://127.0.0.1:9876/proxy" in l
                   for l in lines), lines
        # the rest of razor-view's stderr (and its rerun server's, which shares it) read as a terminal
        # would: a pipe nobody reads fills and stops the server mid-log
        rest = threading.Thread(target=lambda: lines.extend(view.stderr), daemon=True)
        rest.start()
        for port in (GRPC_PORT, WEB_PORT):
            assert _listening_on(port) and set(_listening_on(port)) <= LOOPBACK, _listening_on(port)
        page = urllib.request.urlopen(f"http://127.0.0.1:{WEB_PORT}/", timeout=10).read().decode()
        assert "<html" in page.lower()
        # a viewer connecting now gets the whole recording from the server's buffer
        saved = tmp_path / "late.rrd"
        with socket.socket() as free:  # the late viewer's own port (rerun listens on one when saving)
            free.bind(("127.0.0.1", 0))
            own_port = free.getsockname()[1]
        late = subprocess.Popen([_viewer_binary(), f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy", "--save", str(saved),
                                 "--port", str(own_port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        n = len(Recording.from_tlog(thesis_rec))
        deadline = time.monotonic() + 60
        got = 0
        while got < n and time.monotonic() < deadline:
            time.sleep(1.0)
            try:
                data, _, _ = read_rrd(saved)
                got = len(data.get("/world/board", ([], []))[0])
            except Exception:  # not yet written whole
                pass
        late.terminate()
        late.wait(10)
        assert got == n
        view.send_signal(signal.SIGINT)
        code = view.wait(60)
        rest.join(10)
        assert code == 0, (code, "".join(lines)[-2000:])
    finally:
        if view.poll() is None:
            view.kill()  # and its server with it (it asked for a SIGTERM when razor-view dies)
            view.wait(10)
    assert not _listening_on(GRPC_PORT) and not _listening_on(WEB_PORT)  # the server went with it
