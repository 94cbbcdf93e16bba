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


FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--window-size=800,600",
]


def _check_screenshot(img: np.ndarray) -> str | None:
    """None when the picture shows a rendered scene and a filled panel, else what is wrong."""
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
    # ... including the scene cloud's checkered table (grey levels, not the white grid).
    grey = (np.abs(canvas - canvas.mean(axis=-1, keepdims=True)).max(axis=-1) < 8) & (canvas.mean(axis=-1) < 215)
    if grey.mean() < 0.02:
        return f"the scene cloud is missing ({grey.mean():.1%} grey table pixels)"
    return None


def _cdp_screenshot(url: str, shot: Path, profile: Path, wait_text: str, timeout_s: float = 90.0) -> str | None:
    """Open `url` in headless Chromium, wait in real time until the page shows `wait_text` and
    the screenshot passes `_check_screenshot`, save it; returns the last problem or None.

    Driven over the DevTools protocol (websockets is installed with viser) rather than with
    `--virtual-time-budget --screenshot`: virtual time runs ahead of a loaded machine, and viser's
    client retries (closing the half-open socket) every virtual second, so on a busy 2-core box
    the page often screenshots disconnected.
    """
    import base64
    import json
    import signal
    import urllib.request

    from PIL import Image
    from websockets.sync.client import connect

    profile.mkdir(parents=True, exist_ok=True)
    cmd = ["nice", "-n", "10", CHROMIUM, *FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0"]
    proc = subprocess.Popen(
        [*cmd, "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    t0 = time.monotonic()
    problem = "chromium did not start"

    def left() -> float:
        return timeout_s - (time.monotonic() - t0)

    try:
        port_file = profile / "DevToolsActivePort"
        while not (port_file.is_file() and port_file.read_text().strip()):
            if left() < 0 or proc.poll() is not None:
                return problem
            time.sleep(0.2)
        port = int(port_file.read_text().split()[0])
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=20).read())
        target = next(t for t in targets if t["type"] == "page")
        with connect(target["webSocketDebuggerUrl"], max_size=64 * 2**20, open_timeout=20) as ws:
            ids = iter(range(1, 1 << 30))

            def call(method: str, **params):
                i = next(ids)
                ws.send(json.dumps({"id": i, "method": method, "params": params}))
                while True:
                    msg = json.loads(ws.recv(timeout=max(1.0, left())))
                    if msg.get("id") == i:
                        if "error" in msg:
                            raise RuntimeError(f"{method}: {msg['error']}")
                        return msg["result"]

            call("Emulation.setDeviceMetricsOverride", width=800, height=600, deviceScaleFactor=1, mobile=False)
            call("Page.navigate", url=url)
            problem = f"the page never showed {wait_text!r}"
            while left() > 0:
                r = call(
                    "Runtime.evaluate", expression="document.body ? document.body.innerText : ''", returnByValue=True
                )
                if wait_text in r["result"].get("value", ""):
                    break
                time.sleep(0.5)
            else:
                return problem
            while left() > 0:  # the scene fades in and software WebGL is slow: poll until drawn
                time.sleep(1.0)
                data = base64.b64decode(call("Page.captureScreenshot", format="png")["data"])
                shot.write_bytes(data)
                img = np.asarray(Image.open(shot).convert("RGB")).astype(np.int32)
                problem = _check_screenshot(img)
                if problem is None:
                    return None
            return problem
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the Chromium process group this test started
        proc.wait()


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (.ci/run installs Debian's chromium)")
def test_page_renders_in_headless_chromium(run_dir, tmp_path):
    page = serve(run_dir, port=_free_port(), block=False, verbose=False)
    connected = []
    page.server.on_client_connect(lambda client: connected.append(client.client_id))
    try:
        shot = Path(os.environ.get(SHOT_ENV, tmp_path / "viewer.png"))
        problem = _cdp_screenshot(page.url, shot, tmp_path / "profile", wait_text="Hypothesis #")
    finally:
        page.stop()
    assert connected, "the page never connected to the viser server"
    assert problem is None, problem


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


@pytest.mark.parametrize("port", [70000, 80, -1])
def test_bad_port_is_a_clear_error(run_dir, port):
    with pytest.raises(AppError, match="out of range; choose one between 1024 and 65535"):
        serve(run_dir, port=port, block=False)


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
