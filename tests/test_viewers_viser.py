"""The viser page: served on a free port, rendered by a real headless Chromium, not blank; a
port in use moves to the next free one and says so; a folder without results is a clear error."""

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.core.errors import AppError
from app.viewers.synthetic import make_synthetic_run
from app.viewers.viser_page import port_is_free, serve

CHROMIUM = next(
    (
        p
        for p in ("/usr/bin/chromium", shutil.which("chromium") or "", shutil.which("chromium-browser") or "")
        if p and Path(p).is_file()
    ),
    None,
)
# Where the screenshot is kept for the closing note (tests write nothing else outside tmp).
SHOT_ENV = "VIEWERS_SCREENSHOT"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_synthetic_run(tmp_path_factory.mktemp("run"), n_frames=2, width=160, height=120, n_hyps=30)


def _screenshot(url: str, shot: Path, profile: Path, timeout_s: float) -> str:
    """One headless Chromium screenshot; returns its stderr. A hung Chromium (its process group,
    which this test started) is killed after `timeout_s`."""
    import signal

    profile.mkdir(parents=True, exist_ok=True)
    cmd = [
        "nice",
        "-n",
        "10",
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={profile}",
        "--window-size=800,600",
        "--virtual-time-budget=15000",
        f"--screenshot={shot}",
        url,
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        err = f"chromium timed out after {timeout_s} s\n" + err
    return err


def _check_screenshot(shot: Path) -> str | None:
    """None when the picture shows a rendered scene and a filled panel, else what is wrong."""
    from PIL import Image

    if not shot.is_file():
        return "no screenshot written"
    img = np.asarray(Image.open(shot).convert("RGB")).astype(np.int32)
    if img.shape[:2] != (600, 800):
        return f"screenshot has shape {img.shape}"
    flat = img.reshape(-1, 3)
    n_colors = len(np.unique(flat[:, 0] * 65536 + flat[:, 1] * 256 + flat[:, 2]))
    if not (img.std() > 20 and n_colors > 300):
        return f"screenshot looks blank: std {img.std():.1f}, {n_colors} colours"
    # The 3D canvas (left of the control panel) holds more than the white background ...
    canvas = img[160:560, 60:440]
    drawn = 1.0 - (canvas > 245).all(axis=-1).mean()
    if drawn < 0.15:
        return f"only {drawn:.0%} of the 3D canvas is drawn"
    # ... including the scene cloud's checkered table (two grey levels, not the white grid).
    grey = (np.abs(canvas - canvas.mean(axis=-1, keepdims=True)).max(axis=-1) < 8) & (canvas.mean(axis=-1) < 215)
    if grey.mean() < 0.02:
        return f"the scene cloud is missing ({grey.mean():.1%} grey table pixels)"
    return None


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (.ci/run installs Debian's chromium)")
def test_page_renders_in_headless_chromium(run_dir, tmp_path):
    """Headless Chromium's virtual time can run viser's 5 s connect timeout out before a loaded
    machine opens the websocket, so one retry is allowed; both attempts must connect and draw."""
    page = serve(run_dir, port=_free_port(), block=False, verbose=False)
    connected = []
    page.server.on_client_connect(lambda client: connected.append(client.client_id))
    problems = []
    try:
        for attempt in range(2):
            shot = Path(os.environ.get(SHOT_ENV, tmp_path / f"viewer{attempt}.png"))
            shot.unlink(missing_ok=True)
            n_before = len(connected)
            err = _screenshot(page.url, shot, tmp_path / f"profile{attempt}", timeout_s=75)
            problem = _check_screenshot(shot)
            if problem is None and len(connected) == n_before:
                problem = "the page never connected to the viser server"
            if problem is None:
                break
            problems.append(f"attempt {attempt}: {problem}; chromium: {err[-500:]}")
        else:
            pytest.fail("\n".join(problems))
    finally:
        page.stop()


def test_port_in_use_moves_to_the_next_free_port(run_dir, capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        assert not port_is_free("127.0.0.1", port)
        page = serve(run_dir, port=port, block=False, load_robot=False)
        try:
            assert page.port != port and page.port > port
            assert any("in use" in n for n in page.notes)
        finally:
            page.stop()
    out = capsys.readouterr().out
    assert f"port {port}" in out and "in use" in out and str(page.port) in out


def test_empty_run_folder_is_a_clear_error(tmp_path):
    with pytest.raises(AppError, match="holds no results"):
        serve(tmp_path, port=_free_port(), block=False)
    r = subprocess.run(
        [sys.executable, "-m", "app", "view", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert r.returncode == 2 and "holds no results" in r.stderr and "Traceback" not in r.stderr


def test_bad_port_is_a_clear_error(run_dir):
    with pytest.raises(AppError, match="out of range"):
        serve(run_dir, port=70000, block=False)


def test_controls_rebuild_the_scene(run_dir):
    """Frame drop-down, k, threshold, style and selection change what the scene holds."""
    page = serve(run_dir, port=_free_port(), block=False, verbose=False, load_robot=False)
    try:
        pg = page._state
        assert set(pg.nodes) >= {"cloud", "frustum", "hyps", "chosen", "gt", "grasps", "executed", "selected"}
        assert len(pg.nodes["hyps"].batched_positions) == 20  # default top 20 of 30
        pg.sl_k.value = 5
        pg._update_hyps()
        assert len(pg.nodes["hyps"].batched_positions) == 5
        colors = pg.nodes["hyps"].batched_colors
        assert tuple(colors[0]) == (255, 0, 0)  # the best hypothesis is red
        s = pg.rf.estimate.hypothesis_scores
        pg.sl_thr.value = float(np.sort(s)[-3])  # keep the top 3 only
        pg._update_hyps()
        assert len(pg.nodes["hyps"].batched_positions) == 3
        pg.dd_style.value = "points"
        pg._update_hyps()
        assert pg.nodes["hyps"].points.shape == (3 * len(pg.sub), 3)
        pg.sl_sel.value = 2
        pg._update_selected()
        assert "rank 3 of 30" in pg.md_sel.content and "error vs GT" in pg.md_sel.content
        assert "PPF" in pg.md_sel.content or "SIFT" in pg.md_sel.content
        second = page.run.names()[1]
        pg.show(second)
        assert pg.rf.name == second and "image 1" in pg.md_info.content
        pg.cb["cloud"].value = False
        pg._apply_visibility()
        assert pg.nodes["cloud"].visible is False
    finally:
        page.stop()
