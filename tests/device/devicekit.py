"""Helpers for the device suite (kept out of conftest.py so tests can import them)."""

import json
import subprocess
import time

from helpers import script


def run_log(argv, timeout=600, **kw):
    return subprocess.run(script("razor-log") + argv, capture_output=True, text=True,
                          timeout=timeout, **kw)


def wait_for(predicate, timeout, what):
    end = time.time() + timeout
    while time.time() < end:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def read_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None
