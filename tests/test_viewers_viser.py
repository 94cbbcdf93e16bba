"""The viser page: served on a free port, rendered by a real headless Chromium, not blank; a
port in use moves to the next free one and says so; a folder without results is a clear error."""

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.core.errors import AppError
from app.viewers.synthetic import make_synthetic_run
from app.viewers.viser_page import port_is_free, serve

CHROMIUM = next((p for p in ("/usr/bin/chromium", shutil.which("chromium") or "", shutil.which("chromium-browser") or "")
                 if p and Path(p).is_file()), None)
# Where the screenshot is kept for the closing note (tests write nothing else outside tmp).
SHOT_ENV = "VIEWERS_SCREENSHOT"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_synthetic_run(tmp_path_factory.mktemp("run"), n_frames=2, width=160, height=120, n_hyps=30)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (.ci/run installs Debian's chromium)")
def test_page_renders_in_headless_chromium(run_dir, tmp_path):
    from PIL import Image

    page = serve(run_dir, port=_free_port(), block=False, verbose=False)
    connected = []
    page.server.on_client_connect(lambda client: connected.append(client.client_id))
    try:
        shot = Path(os.environ.get(SHOT_ENV, tmp_path / "viewer.png"))
        profile = tmp_path / "chromium-profile"
        profile.mkdir()
        cmd = ["nice", "-n", "10", CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               "--no-first-run", f"--user-data-dir={profile}", "--window-size=800,600",
               "--virtual-time-budget=15000", f"--screenshot={shot}", page.url]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert shot.is_file(), f"no screenshot; chromium said: {r.stderr[-2000:]}"
    finally:
        page.stop()
    assert connected, "the page never connected to the viser server"
    img = np.asarray(Image.open(shot).convert("RGB")).astype(np.int32)
    assert img.shape[:2] == (600, 800)
    flat = img.reshape(-1, 3)
    n_colors = len(np.unique(flat[:, 0] * 65536 + flat[:, 1] * 256 + flat[:, 2]))
    assert img.std() > 20 and n_colors > 300, (img.std(), n_colors)
    # The 3D canvas (left of the control panel) holds more than the white background.
    canvas = img[160:560, 60:440]
    background = (canvas > 245).all(axis=-1)
    assert (~background).mean() > 0.15, (~background).mean()
    # and the GUI panel was filled in (text = dark pixels in the panel region).
    panel = img[60:560, 470:780]
    assert (panel.max(axis=-1) < 100).mean() > 0.01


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
    r = subprocess.run([sys.executable, "-m", "app", "view", str(tmp_path)], capture_output=True, text=True,
                       timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 2 and "holds no results" in r.stderr and "Traceback" not in r.stderr


def test_bad_port_is_a_clear_error(run_dir):
    with pytest.raises(AppError, match="out of range"):
        serve(run_dir, port=70000, block=False)
