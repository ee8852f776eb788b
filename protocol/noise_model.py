"""razor-noise's noise.json, as the tuner and the simulator read it: a file format both sides share.

What its keys mean is the writer's (``host/noise/analysis.py``: per sensor and axis the white
noise, the Gauss-Markov bias and the Allan curve; the magnetometer's heading noise); this module
only reads the file and says in one line what is wrong with it.
"""

from __future__ import annotations

import json

from protocol.errors import RazorError
from protocol.schema import parse


def read_noise_model(path) -> dict:
    """The parsed noise.json; RazorError (one line) for a missing file, one that is not JSON, or
    JSON that is not an object."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = parse(lambda: json.load(f), str(path))
    except OSError as exc:
        raise RazorError(f"cannot read {path}: {exc.strerror}") from None
    except ValueError:
        raise RazorError(f"{path}: not JSON (razor-noise writes noise.json)") from None
    if not isinstance(doc, dict):
        raise RazorError(f"{path}: not a noise model of razor-noise (not a JSON object)")
    return doc
