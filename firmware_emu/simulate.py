"""Simulated recordings: what the emulated board sends for a scenario, read straight from its USB
side (no pty), as a Recording with truth, or written to a tlog with its manifest (razor-sim).

``record`` is also the ``razor.simulator`` entry point, through which a host program (razor-tune
--simulate) runs it in its own process without importing the device side; given a cache folder,
it makes a run once and copies it from there afterwards.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
import hashlib
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np

from pymavlink.dialects.v20 import common as mavlink

import protocol
from firmware_emu.board import Board
from firmware_emu.motion import kinematics
from firmware_emu.sensor_model import SensorModel
from firmware_emu.sources import SimSource, default_sensor, sensor_by_name
from protocol import Encoder, RazorError, Recording, codec, decode_all, params as param_table
from protocol.codec import BOARD_COMPONENT, BOARD_SYSTEM, HOST_COMPONENT, HOST_SYSTEM
from protocol.manifest import manifest_path, new_manifest, write_manifest
from protocol.recording import HIGHRES_IMU

STEP_USEC = 1_000_000  # the board runs a second of device time between reads of its output
CACHE_RUNS = 32  # the runs a cache folder keeps, the most recently used


def sensor_model(scenario: str, *, sensor: str | None = None, noise: dict | None = None,
                 noise_name: str = "noise.json", turn_on_bias_deg_s: float | None = None, seed: int = 0,
                 declination_deg: float | None = None) -> SensorModel:
    """The named sensor (default: the scenario's) with a measured noise model (razor-noise's
    noise.json, parsed; noise_name names it in errors), a fresh gyro turn-on bias drawn with seed
    from N(0, turn_on_bias_deg_s) per axis, and the place's declination; RazorError for a bad one."""
    model = sensor_by_name(sensor or default_sensor(scenario))
    if noise is not None:
        try:
            model = model.with_noise(noise, noise_name)
        except ValueError as exc:
            raise RazorError(str(exc)) from None
    bias = turn_on_bias_deg_s
    if bias is not None:
        if not (math.isfinite(bias) and 0 <= bias <= 50):
            raise RazorError(f"--turn-on-bias {bias:g}: give a standard deviation of 0-50 deg/s")
        model = model.with_turn_on_bias(math.radians(bias), seed)
    if declination_deg is not None:
        if not (math.isfinite(declination_deg) and abs(declination_deg) <= 180):
            raise RazorError(f"--declination {declination_deg:g}: give -180 to 180 degrees")
        model = model.with_declination(declination_deg)
    return model


def simulate(scenario: str, duration_s: float | None = None, *, seed: int = 0,
             params: dict | None = None, model: SensorModel | None = None,
             sensor: str | None = None) -> tuple[Recording, dict]:
    """A simulated Recording (with truth and device metadata) and its description: what the
    emulated board's firmware sends, read straight from its USB side (no pty), the stream on from
    boot; the device's HEARTBEAT, AUTOPILOT_VERSION and parameters are its own answers."""
    source = SimSource(scenario, model=model, seed=seed, sensor=sensor)
    duration_s = source.scenario.default_duration_s if duration_s is None else duration_s
    if not duration_s > 0:
        raise RazorError(f"duration must be positive, not {duration_s:g}")
    board = Board(source, params=params, stream_on_boot=True)
    host = Encoder(HOST_SYSTEM, HOST_COMPONENT)
    board.native.give(host.encode(mavlink.MAVLink_command_long_message(
        BOARD_SYSTEM, BOARD_COMPONENT, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
        mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
        + host.encode(mavlink.MAVLink_param_request_list_message(BOARD_SYSTEM, BOARD_COMPONENT)))
    wanted = int(round(duration_s * board.boot_params["IMU_ODR_HZ"]))
    chunks, frame_ends, kinds, size, imu = [], [], [], 0, 0
    while imu < wanted:
        data, ends, msgids = board.collect(board.now_usec + STEP_USEC)
        chunks.append(data)
        frame_ends.append(ends + size)
        kinds.append(msgids)
        size += len(data)
        imu += int((msgids == HIGHRES_IMU).sum())
    data = b"".join(chunks)
    ends = np.concatenate(frame_ends)
    starts = np.concatenate(([0], ends[:-1]))
    is_imu = np.concatenate(kinds) == HIGHRES_IMU
    rows = codec.frame_rows(np.frombuffer(data, np.uint8), starts[is_imu][:wanted], HIGHRES_IMU)
    others = decode_all(b"".join(data[s:e] for s, e in zip(starts[~is_imu], ends[~is_imu])))
    heartbeat = [m for m in others if m.get_type() == "HEARTBEAT"][-1]
    version = next(m for m in others if m.get_type() == "AUTOPILOT_VERSION").to_dict()
    version.pop("mavpackettype")
    device_params = {param_table.decode_param_id(m.param_id): float(m.param_value)
                     for m in others if m.get_type() == "PARAM_VALUE"}
    t = rows["time_usec"].astype(np.int64)
    truth = kinematics(source.scenario, t * 1e-6, source.model.earth_field, source.model.gravity).q
    vec = lambda p: np.stack([rows[a + p].astype(np.float64) for a in "xyz"], axis=1)  # noqa: E731
    rec = Recording(time_usec=t, gyro=vec("gyro"), accel=vec("acc"), mag=vec("mag"),
                    temperature=rows["temperature"].astype(np.float64),
                    fields_updated=rows["fields_updated"], truth_q=truth)
    rec.meta = {"params": device_params,
                "device": {"heartbeat": {"type": heartbeat.type, "autopilot": heartbeat.autopilot,
                                         "system_status": heartbeat.system_status},
                           "autopilot_version": version}}
    description = {"source": source.describe(), "duration_s": duration_s,
                   "sensor_model": dataclasses.asdict(source.model), "params": device_params,
                   "device": board.describe()}
    return rec, description


def record(path: str, scenario: str, duration_s: float | None = None, *, seed: int = 0,
           params: dict | None = None, sensor: str | None = None, cache: str | None = None,
           **model) -> Recording | None:
    """``simulate`` written to the tlog at path (host times from now), with its manifest beside it
    (its ``site``: the simulated declination and hard iron), and returned; model:
    ``sensor_model``'s options. cache: a folder of earlier runs: one made with the same options and
    the same simulator (``source_digest``) is copied from it, manifest and all, instead of made
    again (None returned: the file is the recording, and not read back for nothing)."""
    if cache is not None:
        stored = os.path.join(cache, _cache_key(os.path.basename(path), scenario, duration_s, seed,
                                                params, sensor, model))
        if _copy_run(stored, path):
            return None
    start = dt.datetime.now(dt.timezone.utc)
    rec, description = simulate(scenario, duration_s, seed=seed, params=params, sensor=sensor,
                                model=sensor_model(scenario, sensor=sensor, seed=seed, **model))
    rec.to_tlog(path, start_host_usec=int(start.timestamp() * 1e6))
    stop = dt.datetime.now(dt.timezone.utc)
    sensors = description["sensor_model"]
    manifest = new_manifest(
        os.path.basename(path), start.isoformat(), complete=True, stop_reason="finished",
        stop_utc=stop.isoformat(), device=description["device"], params=description["params"],
        samples_received=len(rec), emulator=description,
        site={"declination_deg": sensors["earth_field"]["declination_deg"],
              "hard_iron_gauss": list(sensors["mag"]["hard_iron_gauss"])})
    write_manifest(manifest_path(path), manifest)
    if cache is not None:
        _store_run(path, stored)
    return rec


@functools.cache
def source_digest() -> str:
    """What decides a simulated run besides its options, as a hash: the device side's sources and
    compiled firmware, and protocol's (the tlog, the parameters); any edit or rebuild changes it."""
    h = hashlib.sha256()
    for folder in (Path(__file__).parent, Path(protocol.__file__).parent):
        for f in sorted(folder.rglob("*")):
            if f.suffix in (".py", ".c", ".h", ".so") and "__pycache__" not in f.parts:
                h.update(f"{f.relative_to(folder.parent)}\n".encode())
                h.update(f.read_bytes())
    return h.hexdigest()


def _cache_key(name: str, scenario: str, duration_s, seed: int, params, sensor, model: dict) -> str:
    """A run's name in a cache folder: the hash of its options (the noise model's numbers among
    them) and of ``source_digest``."""
    options = json.dumps({"name": name, "scenario": scenario, "duration_s": duration_s, "seed": seed,
                          "params": params, "sensor": sensor, "model": model}, sort_keys=True, default=repr)
    return hashlib.sha256(f"{source_digest()}\n{options}".encode()).hexdigest()[:32]


def _copy_run(stored: str, path: str) -> bool:
    """The stored run (stored.tlog and its manifest stored.json) copied to path; False if there is none."""
    try:
        shutil.copyfile(stored + ".tlog", path)
        shutil.copyfile(stored + ".json", manifest_path(path))
    except FileNotFoundError:
        return False
    for f in (stored + ".tlog", stored + ".json"):
        os.utime(f)  # recently used: kept longest
    return True


def _store_run(path: str, stored: str) -> None:
    """The run at path kept in the cache folder (each file renamed into place whole, so a run
    started at the same time never copies half of one), the least recently used beyond
    CACHE_RUNS removed. A folder that cannot be written keeps nothing: the run is made again."""
    folder = os.path.dirname(stored)
    try:
        os.makedirs(folder, exist_ok=True)
        for src, dst in ((manifest_path(path), stored + ".json"), (path, stored + ".tlog")):
            part = f"{dst}.{os.getpid()}.part"
            shutil.copyfile(src, part)
            os.replace(part, dst)
        runs = sorted(Path(folder).glob("*.tlog"), key=lambda f: f.stat().st_mtime, reverse=True)
        for old in runs[CACHE_RUNS:]:
            old.unlink(missing_ok=True)
            old.with_suffix(".json").unlink(missing_ok=True)
    except OSError:
        return
