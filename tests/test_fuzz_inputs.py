"""Issue 30: every importer's input (a ROS 2 bag's MCAP too, issue 35) and the tlog reader fuzzed with hypothesis. Arbitrary or
mutated bytes give a result or one RazorError (the error the programs turn into one line), never
another exception; and what an importer writes never holds inf or NaN where a sample's values go.
Each test is bounded (a few seconds); docs/logging.md, "Fuzzed inputs", says what they found.

The SparkFun importer's oversized times and huge values (issue 30, N21) are another change's:
the generated logs here keep their numbers in the firmware's own ranges, to find other faults."""

import os
import warnings

import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, given, settings, strategies as st

from helpers import REPO, make_recording
from host.cli import imports
from host.datasets import broad, sparkfun
from protocol import RazorError
from protocol import sparkfun as stock
from protocol.recording import Recording
from test_broad import fake_trial

# 60 examples a test in the suite; RAZOR_FUZZ_EXAMPLES for a long run (docs/logging.md)
FUZZ = settings(max_examples=int(os.environ.get("RAZOR_FUZZ_EXAMPLES", "60")), deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def mutated(data: bytes, draw) -> bytes:
    """data with a few bytes flipped, inserted, deleted or cut off."""
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 8))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "cut"]))
        at = draw(st.integers(0, max(len(out) - 1, 0)))
        if op == "flip" and out:
            out[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and out:
            out[at] = draw(st.integers(0, 255))
        elif op == "insert":
            out[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del out[at:at + draw(st.integers(1, 16))]
        elif op == "cut":
            del out[at:]
    return bytes(out)


def written_samples_are_finite(rec: Recording, tmp_path) -> None:
    """The recording through a tlog and back: the sample values that went into it are finite."""
    path = tmp_path / "out.tlog"
    rec.to_tlog(str(path), start_host_usec=0)
    back = Recording.from_tlog(str(path), warn=False)
    for name in ("gyro", "accel", "mag"):
        assert np.isfinite(getattr(back, name)).all(), name
    assert (np.diff(back.time_usec) > 0).all()


# --- the tlog reader ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tlog_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("tlog") / "base.tlog"
    make_recording(n=40).to_tlog(str(path), start_host_usec=0)
    return path.read_bytes()


@FUZZ
@given(st.data())
def test_a_mutated_tlog_loads_or_fails_with_one_error(tlog_bytes, tmp_path, data):
    path = tmp_path / "m.tlog"
    path.write_bytes(mutated(tlog_bytes, data.draw))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rec = Recording.from_tlog(str(path), warn=False)
    except RazorError:
        return
    assert len(rec) > 0 and (np.diff(rec.time_usec) >= 0).all() or len(rec.meta.get("load", {}))


@FUZZ
@given(st.binary(max_size=600))
def test_arbitrary_bytes_load_as_a_tlog_or_fail_with_one_error(tmp_path, data):
    path = tmp_path / "a.tlog"
    path.write_bytes(data)
    try:
        Recording.from_tlog(str(path), warn=False)
    except RazorError:
        pass


# --- the BROAD importer ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def trial_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("broad") / "base.mat"
    fake_trial(str(path), n=50)
    return path.read_bytes()


def imported_broad(path, tmp_path) -> None:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # an overflow is a fault, not a note
            trial = broad.read_trial(str(path))
            rec, _ = broad.to_recording(trial)
    except RazorError:
        return
    written_samples_are_finite(rec, tmp_path)


@FUZZ
@given(st.data())
def test_a_mutated_broad_trial_imports_or_fails_with_one_error(trial_bytes, tmp_path, data):
    path = tmp_path / "m.mat"
    path.write_bytes(mutated(trial_bytes, data.draw))
    imported_broad(path, tmp_path)


ODD_VALUES = st.sampled_from([
    np.zeros((0, 3)), np.array([[1e300, 0.0, 0.0]] * 50), np.array([["a", "b", "c"]] * 50),
    np.array([[1 + 2j, 0, 0]] * 50), np.array([[np.inf, 0, 0]] * 50), np.ones((50, 3), np.int8),
    np.ones((50, 3), bool), np.array([[3e38, -3e38, 1e-320]] * 50), "text", np.array([]),
    {"a": 1}, np.ones((50, 3, 1)), np.array([[0.0]]), np.array([[1e-300]]), np.array([[1e300]]),
    np.array([[-5.0]]), np.array([[np.nan]]), np.array([[1e7]]), np.ones((50, 1)) * 1e300,
])


@FUZZ
@given(st.dictionaries(st.sampled_from(broad.KEYS + ("info",)), ODD_VALUES, min_size=1, max_size=3))
def test_a_broad_trial_with_odd_fields_imports_or_fails_with_one_error(tmp_path, replace):
    path = tmp_path / "odd.mat"
    d = fake_trial(str(path), n=50)
    d.update(replace)
    scipy.io.savemat(str(path), d)
    imported_broad(path, tmp_path)


@pytest.mark.parametrize("key, value, said", [
    ("sampling_rate", np.array([]), "sampling_rate nan"),
    ("imu_gyr", np.array([["a", "b", "c"]] * 50), "imu_gyr is not an array of real numbers"),
    ("imu_acc", np.array([[1e300, 0.0, 0.0]] * 50), "imu_acc has values beyond what a tlog's float32 holds"),
    ("sampling_rate", np.array([[1e7]]), "sampling_rate 10000000.0 and 50 samples"),
    ("sampling_rate", np.array([[1e-300]]), "sampling_rate 1e-300 and 50 samples"),
    ("opt_quat", np.full((50, 4), 1e300), "opt_quat has rows that are no rotation"),
])
def test_what_the_fuzzing_found_in_broad_trials_is_one_line(tmp_path, capsys, key, value, said):
    """The findings of the first run, each once: they were tracebacks or inf/garbage in the tlog."""
    d = fake_trial(str(tmp_path / "t.mat"), n=50)
    d[key] = value
    scipy.io.savemat(str(tmp_path / "t.mat"), d)
    assert imports.main(["broad", str(tmp_path / "t.mat"), "--out", str(tmp_path / "t.tlog")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0] and "Traceback" not in err[0], err
    assert not (tmp_path / "t.tlog").exists()


def test_a_trial_that_crashes_scipys_reader_is_one_line(tmp_path, capsys):
    """A mutated trial (tests/data/broad_loadmat_crash.mat) on which scipy 1.17.1's loadmat
    dies of a segmentation fault: it took razor-import with it (and the fuzzing run)."""
    path = os.path.join(REPO, "tests", "data", "broad_loadmat_crash.mat")
    assert imports.main(["broad", path, "--out", str(tmp_path / "t.tlog")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a readable MATLAB file" in err[0], err


# --- the SparkFun importer ------------------------------------------------------------------

def stock_line(draw) -> str:
    """A line of the stock firmware's (its columns, values in its own ranges), or its garbage."""
    kind = draw(st.sampled_from(["data", "data", "data", "garbage", "cut", "command"]))
    if kind == "garbage":
        return draw(st.text(max_size=40))
    if kind == "command":
        return draw(st.sampled_from(["", "Sample rate: 100", "c", "IMU OK", "1, 2", ", ,"]))
    columns = draw(st.sampled_from(["tagm", "tag", "tagmq", "tagmqe", "tagmqeh"]))
    values = {"t": draw(st.integers(0, 2**32 - 1))}  # millis(): 32 bits (beyond: N21)
    for c in columns[1:]:
        count = stock.COLUMNS[c][0]
        values[c] = [draw(st.floats(-2000, 2000, allow_nan=False)) for _ in range(count)]
        values[c] = values[c][0] if count == 1 else values[c]
    line = stock.format_line(columns, values)
    if kind == "cut":
        line = line[:draw(st.integers(0, len(line)))]
    return line


@FUZZ
@given(st.data())
def test_a_corrupted_stock_log_imports_or_fails_with_one_error(tmp_path, data):
    lines = [stock_line(data.draw) for _ in range(data.draw(st.integers(0, 30)))]
    raw = "".join(line if line.endswith("\n") else line + "\r\n" for line in lines).encode("latin-1", "replace")
    path = tmp_path / "LOG.TXT"
    path.write_bytes(mutated(raw, data.draw) if data.draw(st.booleans()) and raw else raw)
    columns = data.draw(st.sampled_from([None, None, "tagm", "tag", "ta", "xyz", "tagmqeh"]))
    try:
        rec, _ = sparkfun.read_log(str(path), columns)
    except RazorError:
        return
    written_samples_are_finite(rec, tmp_path)


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    """A bag razor-export writes (300 samples, the field at half the rate, truth), its MCAP's bytes."""
    from host.export.rosbag2 import write_bag

    folder = tmp_path_factory.mktemp("fuzz_bag")
    write_bag(make_recording(300), str(folder / "bag"))
    return folder / "bag"


@FUZZ
@given(st.data())
def test_a_corrupted_bag_imports_or_fails_with_one_error(small_bag, tmp_path, data):
    """A ROS 2 bag whose MCAP has bytes flipped, inserted, deleted or cut off: a recording with
    finite samples, or one RazorError (MCAP as rosbags writes it has no checksums: a flipped value
    is imported as it is, where it is finite)."""
    from host.datasets import rosbag2

    bag = tmp_path / "bag"
    bag.mkdir(exist_ok=True)
    (bag / "metadata.yaml").write_bytes((small_bag / "metadata.yaml").read_bytes())
    (bag / "bag.mcap").write_bytes(mutated((small_bag / "bag.mcap").read_bytes(), data.draw))
    try:
        rec, _ = rosbag2.read_bag(str(bag))
    except RazorError:
        return
    written_samples_are_finite(rec, tmp_path)
