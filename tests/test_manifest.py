"""The manifest: schema validation naming the bad key, and atomic replacement."""

import json
import os

import pytest

from protocol import ManifestError
from protocol.manifest import (LOSS_CAUSES, manifest_path, new_manifest, read_manifest,
                               validate, write_atomic, write_manifest)


def test_new_manifest_has_every_required_key_and_round_trips(tmp_path):
    m = new_manifest("run.tlog", "2026-12-14T12:00:00Z", emulator={"samples_emitted": 3})
    assert set(m["samples_lost"]) == {"total", *LOSS_CAUSES}
    path = tmp_path / "run.json"
    write_manifest(path, m)
    assert read_manifest(path) == m
    assert [p.name for p in tmp_path.iterdir()] == ["run.json"]  # no temporary left behind


def test_nan_is_stored_as_null(tmp_path):
    m = new_manifest("r.tlog", "t", clock={"device_ppm": float("nan")})
    write_manifest(tmp_path / "r.json", m)
    assert json.loads((tmp_path / "r.json").read_text())["clock"]["device_ppm"] is None


@pytest.mark.parametrize("change, message", [
    (lambda m: m.pop("samples_received"), "missing key 'samples_received'"),
    (lambda m: m.update(complete="yes"), "key 'complete' should be bool"),
    (lambda m: m.update(crc_errors=True), "key 'crc_errors' should be int"),
    (lambda m: m.update(source="stationary"), "key 'source' should be dict or null"),
    (lambda m: m["samples_lost"].update(crc=2), "total 0 != sum of causes 2"),
    (lambda m: m["gaps"].append({"start": 1}), r"gaps\[0\] needs start, end and cause"),
])
def test_validation_names_the_key(change, message):
    m = new_manifest("r.tlog", "t")
    change(m)
    with pytest.raises(ManifestError, match=message):
        validate(m)


def test_read_errors_are_clear(tmp_path):
    with pytest.raises(ManifestError, match="no such manifest"):
        read_manifest(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ManifestError, match="not valid JSON at line 1"):
        read_manifest(tmp_path / "bad.json")


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path):
    path = tmp_path / "m.json"
    write_atomic(path, "old")

    class Boom:
        def __str__(self):
            raise RuntimeError("boom")

    with pytest.raises(TypeError):
        write_atomic(path, Boom())  # the write fails before the rename
    assert path.read_text() == "old"
    assert os.listdir(tmp_path) == ["m.json"]


def test_manifest_path():
    assert manifest_path("a/b.tlog") == "a/b.json"
    assert manifest_path("a/b") == "a/b.json"
