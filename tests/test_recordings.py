"""The shipped sample recordings load, are self-describing, and equal what the simulator makes now."""

import pathlib
import warnings

import numpy as np
import pytest

from firmware_emu.simulate import simulate
from protocol import Recording, TlogWarning
from protocol.manifest import read_manifest

RECORDINGS = pathlib.Path(__file__).resolve().parents[1] / "recordings"
SAMPLES = {"thesis_20s.tlog": "thesis", "stationary_20s.tlog": "stationary",
           "heading-wrap_20s.tlog": "heading-wrap"}


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_sample_recording_is_current(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error", TlogWarning)
        rec = Recording.from_tlog(RECORDINGS / name)
    manifest = read_manifest(RECORDINGS / name.replace(".tlog", ".json"))
    assert manifest["emulator"]["source"]["scenario"] == SAMPLES[name]
    assert rec.meta["params"] == manifest["params"]
    assert rec.has_truth and len(rec) == manifest["samples_received"] == 2000
    fresh, _ = simulate(SAMPLES[name], 20.0, seed=1)
    np.testing.assert_array_equal(rec.time_usec, fresh.time_usec)
    np.testing.assert_array_equal(rec.fields_updated, fresh.fields_updated)
    for field in ("gyro", "accel", "mag", "temperature"):  # float32 on the wire
        np.testing.assert_array_equal(getattr(rec, field), getattr(fresh, field).astype(np.float32),
                                      err_msg=field)
    np.testing.assert_allclose(rec.truth_q, fresh.truth_q, atol=1e-7)
