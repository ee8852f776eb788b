"""No program writes over a recording's tlog or manifest, or over any of its own inputs: it stops
with one line before it computes anything, and the files are as they were."""

import hashlib
import json
import os
import shutil
import subprocess

import pytest

from helpers import script
from protocol import RazorError
from protocol.outputs import check_folder, check_outputs, inputs_of, recording_of


@pytest.fixture(scope="module")
def recording(tmp_path_factory, thesis_tlog):
    """A short simulated recording R.tlog with its manifest R.json (copies), and a tuned.toml."""
    folder = tmp_path_factory.mktemp("rec")
    for name in ("R.tlog", "R.json"):
        shutil.copy2(thesis_tlog / name, folder / name)
    (folder / "tuned").mkdir()
    (folder / "tuned" / "tuned.toml").write_text("# settings\n")
    return folder


def digest(folder) -> dict:
    return {os.path.relpath(os.path.join(d, f), folder):
            hashlib.sha256(open(os.path.join(d, f), "rb").read()).hexdigest()
            for d, _, files in os.walk(folder) for f in files}


def refused(argv, cwd):
    before = digest(cwd)
    done = subprocess.run(argv, capture_output=True, text=True, cwd=cwd, timeout=120)
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0] and "Traceback" not in done.stderr, done.stderr
    assert done.stdout == ""  # stopped before it computed anything
    assert digest(cwd) == before  # nothing written, nothing replaced
    return lines[0]


@pytest.mark.parametrize("argv, says", [
    (["razor-ahrs", "R.tlog", "--json", "R.json"], "R.json is the manifest of the recording R.tlog"),
    (["razor-ahrs", "R.tlog", "--json", "R.tlog"], "R.tlog is a recording"),
    (["razor-ahrs", "R.tlog", "--params", "tuned/tuned.toml", "--json", "tuned/tuned.toml"],
     "is an input of this run"),
    (["razor-ahrs", "R.tlog", "--estimate", "R.tlog.npz", "--plots", "R.tlog"], "is a file, not a folder"),
    (["razor-noise", "R.tlog", "--out", "R.tlog"], "is a file, not a folder"),
    (["razor-tune", "R.tlog", "--nominal", "tuned/tuned.toml", "--out", "tuned"], "is an input of this run"),
    (["razor-view", "R.tlog", "--save", "R.rrd", "--stats", "R.json"], "the manifest of the recording R.tlog"),
    (["razor-emu", "--replay", "R.tlog", "--stats", "R.json"], "the manifest of the recording R.tlog"),
    (["razor-sim", "--scenario", "thesis", "--seconds", "5", "--out", "R.tlog"], "R.tlog exists: give --force"),
])
def test_an_output_that_would_destroy_an_input_or_a_recording_is_refused(recording, argv, says):
    assert says in refused(script(argv[0]) + argv[1:], recording)


def test_a_manifest_elsewhere_is_known_by_its_keys(recording, tmp_path):
    moved = tmp_path / "kept.json"
    moved.write_text((recording / "R.json").read_text())
    assert recording_of(moved) is not None  # no tlog beside it, but a manifest's keys
    with pytest.raises(RazorError, match="manifest of the recording R.tlog"):
        check_outputs([str(moved)])
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"rmse_deg": 1.0}))
    check_outputs([str(results)])  # an earlier result may be replaced


def test_links_and_relative_paths_name_the_same_file(recording, tmp_path):
    link = tmp_path / "alias.tlog"
    link.symlink_to(recording / "R.tlog")
    inputs = inputs_of(str(link))
    with pytest.raises(RazorError, match="is a recording"):
        check_outputs([os.path.relpath(recording / "R.tlog")], inputs)
    assert check_folder(str(tmp_path / "new"), ["a.png"], inputs) == [str(tmp_path / "new" / "a.png")]


def test_razor_sim_replaces_a_recording_only_when_told(recording, tmp_path):
    out = tmp_path / "S.tlog"
    argv = script("razor-sim") + ["--scenario", "stationary", "--seconds", "2", "--out", str(out)]
    assert subprocess.run(argv, capture_output=True).returncode == 0
    assert subprocess.run(argv, capture_output=True).returncode == 2
    assert subprocess.run(argv + ["--force"], capture_output=True).returncode == 0


def test_razor_log_never_takes_a_manifest_that_is_there(tmp_path):
    (tmp_path / "L.json").write_text('{"something": "else"}\n')
    done = subprocess.run(script("razor-log") + ["--scenario", "stationary", "--seconds", "2", "--out",
                                                 str(tmp_path / "L")], capture_output=True, text=True)
    assert done.returncode == 2 and "L.json exists" in done.stderr
    assert (tmp_path / "L.json").read_text() == '{"something": "else"}\n'
    assert not (tmp_path / "L.tlog").exists()


@pytest.mark.parametrize("argv, says", [
    (["razor-import", "broad", "R.tlog", "--out", "R.tlog", "--force"], "R.tlog is a recording"),
    (["razor-import", "sparkfun", "R.json", "--out", "R.tlog", "--force"],
     "R.json is the manifest of the recording R.tlog"),
])
def test_razor_import_never_writes_over_its_input_even_with_force(recording, argv, says):
    assert says in refused(script(argv[0]) + argv[1:], recording)


STOCK_LINES = "".join(f"{10 * k}, 0.00, 0.00, 1.00, 0.10, 0.00, 0.00, 20.00, 5.00, -40.00\r\n" for k in range(50))


@pytest.mark.parametrize("force", [[], ["--force"]])
def test_razor_import_names_its_input_when_the_manifest_would_replace_it(tmp_path, force):
    (tmp_path / "X.json").write_text(STOCK_LINES)  # a stock log, saved under a manifest's name
    line = refused(script("razor-import") + ["sparkfun", "X.json", "--out", "X.tlog", *force], tmp_path)
    assert "X.json is an input of this run" in line


def test_razor_import_names_the_file_that_exists_and_force_replaces_an_earlier_output(tmp_path):
    (tmp_path / "LOG0.TXT").write_text(STOCK_LINES)
    (tmp_path / "X.json").write_text('{"an": "earlier output"}\n')
    argv = script("razor-import") + ["sparkfun", "LOG0.TXT", "--out", "X.tlog"]
    assert "X.json exists: give --force" in refused(argv, tmp_path)
    done = subprocess.run(argv + ["--force"], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads((tmp_path / "X.json").read_text())["tlog"] == "X.tlog"
    assert (tmp_path / "LOG0.TXT").read_bytes() == STOCK_LINES.encode()


def _read_only_place() -> str:
    """A folder no file can be made in, even by root: /sys (a read-only place in a container)."""
    import tempfile

    try:
        tempfile.NamedTemporaryFile(dir="/sys").close()
    except OSError:
        return "/sys"
    pytest.skip("/sys takes files here: no read-only place to write into")


@pytest.mark.parametrize("argv, output", [  # folders the program makes, and files in a folder that is there
    (["razor-ahrs", "R.tlog", "--plots", "{ro}/razor-plots"], "{ro}/razor-plots/attitude.png"),
    (["razor-ahrs", "R.tlog", "--json", "{ro}/a.json"], "{ro}/a.json"),
    (["razor-noise", "R.tlog", "--out", "{ro}/razor-noise"], "{ro}/razor-noise/noise.json"),
    (["razor-view", "R.tlog", "--save", "{ro}/v.rrd"], "{ro}/v.rrd"),
    (["razor-sim", "--scenario", "thesis", "--out", "{ro}/s.tlog"], "{ro}/s.tlog"),
    (["razor-tune", "R.tlog", "--out", "{ro}/razor-tuned"], "{ro}/razor-tuned/tuned.toml"),
])
def test_an_output_that_cannot_be_made_is_refused_before_any_work(recording, argv, output):
    """An output in a place that takes no file: one line in razor-log's words, before any work
    (nothing on stdout: no table printed, no filter run), no traceback, no raw errno."""
    ro = _read_only_place()
    line = refused(script(argv[0]) + [a.format(ro=ro) for a in argv[1:]], recording)
    assert f"cannot write {output.format(ro=ro)}: folder {ro} is not writable" in line, line
    assert "Errno" not in line


def test_check_writable_names_the_file_in_the_way(tmp_path):
    from protocol.outputs import check_writable

    (tmp_path / "f").write_text("")
    with pytest.raises(RazorError, match="f is a file, not a folder"):
        check_writable(tmp_path / "f" / "out.json")
    check_writable(tmp_path / "new" / "deeper" / "out.json")  # made by the program: its parent takes files
    assert not (tmp_path / "new").exists()


def test_razor_import_names_the_file_it_was_asked_for_when_it_cannot_be_made(tmp_path):
    """Not its temporary (s.tlog.part), which the user never named."""
    ro = _read_only_place()
    (tmp_path / "LOG0.TXT").write_text(STOCK_LINES)
    line = refused(script("razor-import") + ["sparkfun", "LOG0.TXT", "--out", f"{ro}/s.tlog"], tmp_path)
    assert f"cannot write {ro}/s.tlog: folder {ro} is not writable" in line and ".part" not in line, line
