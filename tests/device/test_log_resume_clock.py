"""The device clock across a --resume at speed 1 (issue 30, N22): the emulated board that goes on
after a kill -9 keeps time as a board that kept running would, and the fit of its clock against
the host's does not span the two runs, so a resumed recording's ``device_rate_ppm`` is a fresh
one's (a few ppm to tens), not -33,083."""

import signal
import subprocess
import time

import pytest

from helpers import script
from devicekit import read_json, run_log, wait_for

pytestmark = pytest.mark.device

RATE_PPM_LIMIT = 300  # a fresh run at speed 1 measures some -10 ppm; the fault gave -33,083


@pytest.mark.slow
def test_a_resumed_run_at_speed_1_keeps_the_device_clock(tmp_path):
    out = str(tmp_path / "r")
    proc = subprocess.Popen(script("razor-log") + ["--scenario", "stationary", "--rate", "50", "--seconds", "40",
                                                   "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (read_json(out + ".json") or {}).get("samples_received", 0) > 300, 60, "6 s of samples")
    time.sleep(1.0)  # samples after the manifest's last rewrite: the resume reads them from the tlog
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    time.sleep(2.0)
    resumed = run_log(["--resume", out], timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    manifest = read_json(out + ".json")
    assert manifest["complete"], manifest["stop_reason"]
    ppm = manifest["clock"]["device_rate_ppm"]
    assert ppm is not None and abs(ppm) < RATE_PPM_LIMIT, ppm
    down = [g for g in manifest["gaps"] if g["cause"] == "disconnected" and "start_device_s" in g]
    assert len(down) == 1, manifest["gaps"]
    host_s = (_usec(down[0]["end"]) - _usec(down[0]["start"])) * 1e-6
    device_s = down[0]["end_device_s"] - down[0]["start_device_s"]
    # the board ran on while the logger was down: as much device time as host time passed
    assert abs(device_s - host_s) < 0.1, (device_s, host_s)


def _usec(utc: str) -> int:
    import datetime as dt
    return round(dt.datetime.fromisoformat(utc.replace("Z", "+00:00")).timestamp() * 1e6)
