"""Files beside a recording, attacked (issue 30, N2 and N17): a symbolic link planted at an output
or at the temporary a program writes first, and names too long for the file system. The programs
that write files (razor-ahrs, razor-noise, razor-tune, razor-sim, razor-import, razor-export, razor-view --save)
refuse a link with one line, never write through one, and refuse a name too long, or one whose
temporary would be, with one line naming it, before they compute anything."""

import os
import subprocess

import pytest

from helpers import script
from test_outputs import STOCK_LINES
from protocol.files import UnsafePathError, check_names, create, open_append, replacing, write_atomic

PRECIOUS = b"precious: must never be overwritten\n"


@pytest.fixture
def work(tmp_path, thesis_tlog):
    """A folder of its own with the recording linked in by hard link (read, never written), a stock
    log to import, and a file someone cares about, victim.txt."""
    for name in ("R.tlog", "R.json"):
        os.link(thesis_tlog / name, tmp_path / name)
    (tmp_path / "LOG0.TXT").write_text(STOCK_LINES)
    (tmp_path / "victim.txt").write_bytes(PRECIOUS)
    (tmp_path / "out").mkdir()
    return tmp_path


def run(argv, cwd):
    return subprocess.run(script(argv[0]) + argv[1:], capture_output=True, text=True, cwd=cwd, timeout=300)


def one_line(done, code=2) -> str:
    assert done.returncode == code, (done.returncode, done.stdout, done.stderr)
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0] and "Traceback" not in done.stderr, done.stderr
    return lines[0]


def listing(folder) -> dict:
    """Every entry under folder, links as links: name -> link target or bytes."""
    out = {}
    for d, dirs, files in os.walk(folder):
        for f in files + [x for x in dirs if os.path.islink(os.path.join(d, x))]:
            p = os.path.join(d, f)
            out[os.path.relpath(p, folder)] = ("->", os.readlink(p)) if os.path.islink(p) else open(p, "rb").read()
    return out


LINKED_OUTPUTS = [  # (argv, the output a link is planted at)
    (["razor-ahrs", "R.tlog", "--json", "res.json"], "res.json"),
    (["razor-ahrs", "R.tlog", "--estimate", "est.csv"], "est.csv"),
    (["razor-ahrs", "R.tlog", "--plots", "out"], "out/attitude.png"),
    (["razor-noise", "R.tlog", "--out", "out"], "out/allan_gyro.png"),
    (["razor-noise", "R.tlog", "--out", "out"], "out/noise.json"),
    (["razor-tune", "R.tlog", "--out", "out"], "out/tune.json"),
    (["razor-sim", "--scenario", "thesis", "--seconds", "5", "--out", "S.tlog"], "S.tlog"),
    (["razor-sim", "--scenario", "thesis", "--seconds", "5", "--out", "S.tlog"], "S.json"),
    (["razor-import", "sparkfun", "LOG0.TXT", "--out", "X.tlog"], "X.tlog"),
    (["razor-import", "sparkfun", "LOG0.TXT", "--out", "X.tlog"], "X.json"),
    (["razor-export", "R.tlog", "--csv", "E.csv"], "E.csv"),
    (["razor-export", "R.tlog", "--rosbag2", "B"], "B"),  # a bag is a folder
    (["razor-view", "R.tlog", "--save", "V.rrd"], "V.rrd"),
    (["razor-view", "R.tlog", "--save", "V.rrd", "--stats", "vs.json"], "vs.json"),
]


@pytest.mark.parametrize("dangling", [False, True], ids=["to-a-file", "dangling"])
@pytest.mark.parametrize("argv, at", LINKED_OUTPUTS, ids=[f"{a[0]}:{at}" for a, at in LINKED_OUTPUTS])
def test_a_link_planted_at_an_output_is_refused(work, argv, at, dangling):
    """One line naming the link, exit 2, nothing computed, nothing written: the file it points to
    is as it was, and a dangling one's target is not created."""
    if at == "out/allan_gyro.png":
        from host.cli.noise import OUTPUTS
        assert "allan_gyro.png" in OUTPUTS
    target = work / ("nothing-here.bin" if dangling else "victim.txt")
    os.symlink(target, work / at)
    before = listing(work)
    done = run(argv, work)
    line = one_line(done)
    assert f"{at} is a symbolic link" in line, line
    assert done.stdout == ""
    assert listing(work) == before
    assert (work / "victim.txt").read_bytes() == PRECIOUS and not (work / "nothing-here.bin").exists()


def test_a_link_planted_at_a_temporary_name_is_never_written_through(work):
    """The temporaries are new files of random names, created exclusively: a link at the names
    programs used to write first (``E.npz.tmp.npz``, ``X.tlog.part``) is left alone, and the
    outputs are written."""
    for name in ("est.npz.tmp.npz", "est.csv.tmp", "X.tlog.part"):
        os.symlink(work / "victim.txt", work / name)
    for argv in (["razor-ahrs", "R.tlog", "--estimate", "est.npz"], ["razor-ahrs", "R.tlog", "--estimate", "est.csv"],
                 ["razor-import", "sparkfun", "LOG0.TXT", "--out", "X.tlog"]):
        done = run(argv, work)
        assert done.returncode == 0, done.stderr
    assert (work / "victim.txt").read_bytes() == PRECIOUS
    assert (work / "est.npz").stat().st_size > 0 and (work / "est.csv").stat().st_size > 0
    assert (work / "X.tlog").stat().st_size > 0


@pytest.mark.parametrize("length, too_long", [
    (250, "temporary"),  # the name fits (255 bytes), its temporary (.NAME.json.XXXXXXXX.tmp) does not
    (256, "name"),
])
def test_an_output_name_too_long_is_refused_naming_it(work, length, too_long):
    """ENAMETOOLONG is checked before anything is computed: one line naming the file whose name is
    too long (the output, or the temporary made from it), never a traceback."""
    name = "a" * (length - len(".json")) + ".json"
    for argv in (["razor-ahrs", "R.tlog", "--json", name], ["razor-sim", "--scenario", "thesis", "--seconds", "5", "--out",
                                                             name[:-len(".json")] + ".tlog"]):
        before = listing(work)
        done = run(argv, work)
        line = one_line(done)
        assert "file name too long" in line, line
        named = line.split("file name too long", 1)[1]
        if too_long == "temporary":
            assert ".XXXXXXXX.tmp, made from " in named, line
        else:
            assert "made from" not in named and (name in named or name[:-5] + ".tlog" in named), line
        assert done.stdout == "" and listing(work) == before


# --- the helper itself ------------------------------------------------------------------------

def test_the_helpers_never_write_through_a_link(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_bytes(PRECIOUS)
    for name, dangling in (("a", False), ("b", True)):
        link = tmp_path / name
        os.symlink(tmp_path / "gone" if dangling else victim, link)
        for attempt in (lambda: create(link), lambda: open_append(link), lambda: check_names(link)):
            with pytest.raises(UnsafePathError, match=f"{name} is a symbolic link"):
                attempt()
        write_atomic(link, "replaced")  # a rename replaces the link itself
        assert not link.is_symlink() and link.read_text() == "replaced"
    assert victim.read_bytes() == PRECIOUS and not (tmp_path / "gone").exists()


def test_replacing_leaves_nothing_when_the_write_fails(tmp_path):
    path = tmp_path / "m.json"
    write_atomic(path, "old")
    with pytest.raises(RuntimeError):
        with replacing(path, "w") as f:
            f.write("half")
            raise RuntimeError("boom")
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["m.json"]
