"""The device under test: the emulator (razor-emu in its own process, as a board is) by default,
or a real Razor M0 with ``pytest --device-port /dev/ttyACM0``. Tests that need the emulator's own
counters or injected faults skip on a real board."""

import json
import signal
import subprocess
from dataclasses import dataclass

import pytest

from helpers import script


@dataclass
class Device:
    port: str
    emulated: bool
    proc: subprocess.Popen | None = None
    stats_path: str | None = None

    def stop(self) -> dict | None:
        """Stop the emulator (SIGTERM) and return its final counters."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(timeout=20)
        with open(self.stats_path) as f:
            return json.load(f)


@pytest.fixture
def device_factory(request, tmp_path):
    """device_factory(sim=..., speed=..., faults=..., seed=..., args=(razor-emu's other options)) -> Device."""
    real = request.config.getoption("--device-port")
    started = []

    def make(sim="stationary", speed="1", faults="", seed=0, needs_emulator=False, firmware="razor", args=()):
        if real:
            if needs_emulator:
                pytest.skip("needs the emulator's counters or injected faults")
            return Device(real, emulated=False)
        link = str(tmp_path / f"ttyRAZOR{len(started)}")
        stats = str(tmp_path / f"emu{len(started)}.json")
        argv = script("razor-emu") + ["--scenario", sim, "--speed", str(speed), "--seed", str(seed),
                                      "--link", link, "--stats", stats]
        if faults:
            argv += ["--faults", faults]
        if firmware != "razor":
            argv += ["--firmware", firmware]
        argv += list(args)
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        port = proc.stdout.readline().strip()
        assert port == link, proc.stderr.read()
        dev = Device(port, emulated=True, proc=proc, stats_path=stats)
        started.append(dev)
        return dev

    yield make
    for dev in started:
        if dev.proc.poll() is None:
            dev.proc.kill()
            dev.proc.wait()
