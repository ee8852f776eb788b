"""The emulated board (razor-emu) as a child process of a host program.

The host never imports the device side: razor-log and razor-view start ``python -m firmware_emu``
behind a pty, read its port from its first line of output and its counters from its --stats file;
it dies with its parent.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile

from protocol import RazorError, StreamDecoder


class EmulatorProcess:
    """razor-emu as a child process (the device side is never imported by the host); it dies
    with the logger, and its counters are read from its --stats file."""

    def __init__(self, scenario, speed, faults, seed, uptime_s=0.0, chip_ppm=None, nvm=None, uptime_at=None):
        """uptime_s: the board's clock at start, or at the host's Unix time uptime_at (razor-emu
        --uptime-at: it runs on from then to its start, as a board that kept running)."""
        self.dir = tempfile.mkdtemp(prefix="razor-log-emu-")
        self.link = os.path.join(self.dir, "ttyRAZOR0")
        self.stats_path = os.path.join(self.dir, "stats.json")
        argv = [sys.executable, "-m", "firmware_emu", "--scenario", scenario, "--speed", speed or "1",
                "--seed", str(seed), "--link", self.link, "--stats", self.stats_path,
                "--uptime", f"{uptime_s:.6f}"]
        if uptime_at is not None:
            argv += ["--uptime-at", f"{uptime_at:.6f}"]
        if faults:
            argv += ["--faults", faults]
        if chip_ppm is not None:
            argv += ["--chip-ppm", repr(float(chip_ppm))]
        if nvm is not None:
            argv += ["--nvm", nvm]  # the board's flash row, kept across runs
        self.stderr_path = os.path.join(self.dir, "stderr.txt")
        with open(self.stderr_path, "w") as err:  # a file, not a pipe nobody drains
            self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True,
                                         preexec_fn=_die_with_parent)
        # while it starts (its imports, its board), the host's decoder's compiled kernels load
        # from their cache here: the two overlap, on two cores, instead of one after the other
        StreamDecoder()
        first = self.proc.stdout.readline().strip()
        if not first:
            self.proc.wait()
            message = self.last_error() or "razor-emu did not start"
            shutil.rmtree(self.dir, ignore_errors=True)
            raise RazorError(message)
        self.port = first

    def last_error(self) -> str | None:
        try:
            lines = open(self.stderr_path).read().strip().splitlines()
        except OSError:
            return None
        chosen = [l for l in lines if "error:" in l] or lines
        return chosen[-1].replace("razor-emu: error: ", "") if chosen else None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stats(self):
        try:
            with open(self.stats_path) as f:
                return json.load(f)
        except (OSError, ValueError):
            return None

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        stats = self.stats()
        shutil.rmtree(self.dir, ignore_errors=True)
        return stats


def _die_with_parent():
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass
