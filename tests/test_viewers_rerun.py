"""A .rrd written by app.viewers.rerun_log passes the bundled `rerun rrd verify` and lists the
logged entities (hypotheses included) in `rerun rrd print`."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.core.errors import AppError
from app.viewers import rerun_log
from app.viewers.synthetic import make_synthetic_frame


def _rerun_cli() -> str:
    exe = Path(sys.executable).parent / "rerun"
    if exe.is_file():
        return str(exe)
    found = shutil.which("rerun")
    if found is None:
        pytest.skip("the rerun CLI bundled with rerun-sdk is not on this machine")
    return found


def _cli(*args):
    env = dict(os.environ, RERUN_ANALYTICS="false")
    return subprocess.run([_rerun_cli(), *args], capture_output=True, text=True, timeout=60, env=env)


def test_recording_verifies_and_lists_entities(tmp_path):
    s = make_synthetic_frame(width=64, height=48, n_hyps=10, seed=2)
    path = tmp_path / "run.rrd"
    with rerun_log.recording(path, "zephyr-test") as rec:
        for i in range(2):
            rerun_log.log_estimate(
                rec,
                s["frame"],
                s["model"],
                s["estimate"],
                frame_index=i,
                gt=s["gt_T_cam_obj"],
                T_world_cam=s["T_world_cam"],
                top_k=5,
            )
        Tw = s["T_world_cam"] @ s["estimate"].T_cam_obj @ s["grasps"][0].T_obj_grasp
        ee = np.repeat(Tw[None], 8, axis=0)
        ee[:, 2, 3] += np.linspace(0.15, 0.0, 8)
        rerun_log.log_grasp_trial(
            rec,
            0,
            T_world_grasp=Tw,
            width=0.06,
            success=True,
            ee_trajectory=ee,
            object_trajectory=ee[:, :3, 3] - [0, 0, 0.02],
            label="synthetic",
        )
    assert path.stat().st_size > 10_000
    v = _cli("rrd", "verify", str(path))
    assert v.returncode == 0, v.stdout + v.stderr
    p = _cli("rrd", "print", str(path))
    assert p.returncode == 0, p.stderr
    out = p.stdout + p.stderr
    for entity in (
        "/world/cam/hypotheses/boxes",
        "/world/cam/hypotheses/points",
        "/world/cam/image/rgb",
        "/world/cam/image/depth",
        "/world/cam/chosen",
        "/world/cam/gt",
        "/scores/hypotheses",
        "/overlay/hypotheses",
        "/world/grasp/ee_path",
        "/summary",
    ):
        assert entity in out, f"{entity} missing from rerun rrd print"
    assert "Boxes3D" in out and "Pinhole" in out
    assert "Blueprint" in out  # the default layout travelled with the recording


def test_recording_path_must_be_rrd(tmp_path):
    with pytest.raises(AppError, match=r"\.rrd"):
        rerun_log.open_recording(tmp_path / "x.txt")
