"""razor-view --serve in a real browser: scripts/view_in_browser.py opens the web viewer in headless
Chromium while a recording plays and checks, from the screenshot, that the board and the time
series are drawn. Skipped without Debian's ``chromium`` (CI does not install it); about a minute
on two cores."""

import importlib.util
import pathlib
import sys

import numpy as np
import pytest

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "view_in_browser.py"
spec = importlib.util.spec_from_file_location("view_in_browser", SCRIPT)
vib = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = vib  # its dataclasses look their module up
spec.loader.exec_module(vib)


def _picture(board=True, plots=True, background=255):
    """A viewer-sized picture drawn the way the check reads one: the board's box in the 3D view,
    a zigzag in each plot's colours."""
    img = np.full((vib.HEIGHT, vib.WIDTH, 3), background, np.uint8)
    x0, y0, x1, y1 = vib.content_area(img)
    w, h = x1 - x0, y1 - y0
    for i, reg in enumerate(vib.regions()):
        a, b, c, d = reg.box
        left, top, right, bottom = x0 + int(a * w), y0 + int(b * h), x0 + int(c * w), y0 + int(d * h)
        if i == 0 and board:
            img[top + 100:top + 300, left + 100:left + 400] = (189, 117, 109)  # orange under the ghost
        elif i and plots:
            xs = np.arange(left, right)
            ys = (top + bottom) // 2 + ((xs % 40) - 20)
            img[ys, xs] = vib.SERIES_RGB[i % 3]
    return img


def test_the_check_sees_the_board_and_every_series():
    res = vib.check(_picture())
    assert res["ok"] and res["board_px"] >= vib.MIN_BOARD_PIXELS
    assert min(res["plots"].values()) > 0.9


@pytest.mark.parametrize("board, plots, background", [
    (False, False, 255), (False, False, 12),  # a blank page, light or dark (rerun's loading screen)
    (False, True, 255),  # the plots but no board
    (True, False, 255),  # the board but no series
])
def test_the_check_fails_what_is_not_drawn(board, plots, background):
    assert not vib.check(_picture(board, plots, background))["ok"]


def test_a_legend_alone_is_not_a_series():
    img = _picture(plots=False)
    x0, y0, x1, y1 = vib.content_area(img)
    for reg in vib.regions()[1:]:  # three legend dots in a corner of each plot
        a, b = x0 + int(reg.box[0] * (x1 - x0)) + 10, y0 + int(reg.box[3] * (y1 - y0)) - 60
        for k, rgb in enumerate(vib.SERIES_RGB[:3]):
            img[b + 20 * k:b + 20 * k + 9, a:a + 9] = rgb
    assert not vib.check(img)["ok"]


def test_the_board_moving_is_measured():
    still, moved = _picture(), _picture()
    moved[200:300, 100:300] = 255
    assert vib.check(still, still)["moved_px"] == 0
    assert vib.check(moved, still)["moved_px"] > 500


@pytest.mark.xdist_group("rerun_ports")  # razor-view --serve on rerun's fixed ports, as test_view's
@pytest.mark.skipif(vib.find_chromium() is None,
                    reason="chromium is not installed (Debian: apt-get install chromium); "
                           "scripts/view_in_browser.py needs a browser")
def test_the_web_viewer_draws_the_board_and_the_series_while_a_recording_plays(tmp_path):
    out = tmp_path / "view.png"
    o = vib.run(vib.DEFAULT_RECORDING, str(out), timeout=150)
    if o.code == 2:
        pytest.skip(o.line)  # e.g. another razor-view --serve holds rerun's fixed ports
    console = "\n".join(vib.errors_and_warnings(o.console)[-20:])
    assert o.code == 0, f"{o.line}\nbrowser console:\n{console}"
    assert out.stat().st_size > 50_000  # a drawn viewer, not a blank page
    assert (tmp_path / "view.console.txt").exists()
    assert any("wgpu adapter backend: Gl" in line for line in o.console), console
