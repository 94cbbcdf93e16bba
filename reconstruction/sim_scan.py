"""A simulated scan of a catalogue object, reconstructed, and its pose in the true object's frame.

The one home of the simulated scan that the demo (`run_demo.py`, `app.demo.stages`) and the
scanned-model benchmark (`app.studies.scanned_library`) share: the simulator's scan preset
(`synth --preset scan`) renders each pass of the object on the default ChArUco board (two-sided by
default: standing, then turned over), `reconstruct` fuses the passes in the first pass's frame, and
where the scan has ground truth (simulation) the outcome holds the Chamfer / colour figures and
`T_true_scan`, the scanned mesh's frame in the true object's frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.geometry.board import load_board
from app.geometry.transforms import rotation_error_deg
from reconstruction.evaluate import reconstruction_errors
from reconstruction.measure import true_mesh_of_bop_scene
from reconstruction.mesh import ObjectMesh
from reconstruction.scan import ScanOptions, reconstruct, write_outputs

PASSES = ("upright", "flipped")
"""The two-sided scan: the object standing, then turned over (`synth --scan-pose`)."""
FRAMES_PER_PASS = 24
"""Frames per pass of the two-sided simulated scan (the demo's default)."""
FRAMES_SINGLE_PASS = 36
"""Frames of a one-pass simulated scan (the demo's `--single-pass`)."""
WIDTH, HEIGHT = 640, 480


@dataclass
class ScanOutcome:
    mesh_path: Path
    report: dict
    chamfer_mm: dict | None = None
    """{'scan_to_true', 'true_to_scan', 'mean'} in mm, where the true mesh is known (simulation)."""
    seconds: float = 0.0
    T_true_scan: np.ndarray | None = None
    """Pose of the scanned mesh's frame in the true object's frame (simulated scans only)."""
    mesh: ObjectMesh | None = field(default=None, repr=False)
    """The reconstructed mesh (in the scan's object frame), where it was reconstructed here."""
    timings_s: dict = field(default_factory=dict)
    """'render' and 'reconstruct' seconds, where `scan_simulated_object` made the scan."""
    refused_pass: str | None = None
    """Why a later pass was refused, where `scan_simulated_object` fell back to the first pass."""


def simulate_scan(work: Path, object_name: str, frames: int, seed: int, width: int, height: int,
                  pose: str = "upright", progress: bool = True) -> Path:
    """Render a scan of `object_name` on the default ChArUco board; returns the scene folder.

    `pose` 'flipped' turns the object over first (the second pass of a two-sided scan)."""
    from app.sim.synth import synthesize

    synthesize("scan", work, scenes=1, images_per_scene=frames, seed=seed, width=width, height=height,
               scan_object=object_name, scan_pose=pose, split_name="test", progress=progress)
    return Path(work) / "test" / "000000"


def reconstruct_scan(scan_dirs: Path | list[Path], board, out_dir: Path, voxel: float = 0.002,
                     progress: bool = True) -> ScanOutcome:
    """Reconstruct one scan folder, or several passes over one object (fused in the first's frame)."""
    t0 = time.perf_counter()
    dirs = [Path(d) for d in scan_dirs] if isinstance(scan_dirs, list | tuple) else [Path(scan_dirs)]
    for d in dirs:
        if not d.is_dir():
            raise AppError(f"scan folder {d} does not exist")
    scan_dir = dirs[0]
    if board is None:
        if not (scan_dir / "board.json").is_file():
            raise AppError(f"{scan_dir} has no board.json; pass --board board.json (the board you printed)")
        board = scan_dir / "board.json"
    spec = load_board(board)
    result = reconstruct(dirs, spec, ScanOptions(voxel_size=voxel), progress=progress)
    chamfer, T_true_scan = None, None
    if (scan_dir / "scene_gt.json").is_file() and (scan_dir / "gt" / "board_pose.json").is_file():
        from reconstruction.measure import true_pose_of_bop_scene

        chamfer = scan_chamfer_mm(scan_dir, result)
        T_up_true, _, _ = true_pose_of_bop_scene(scan_dir)
        T_true_scan = np.linalg.inv(T_up_true) @ result.mesh.T_up_obj
        for d, rec in zip(dirs[1:], result.report.get("passes", [])[1:], strict=False):
            rec["gt_error"] = pass_alignment_error(T_up_true, d, rec["T_pass0_pass"])
    write_outputs(result, out_dir, overwrite=True)
    return ScanOutcome(Path(out_dir) / "mesh.obj", result.report, chamfer, time.perf_counter() - t0, T_true_scan,
                       mesh=result.mesh)


def pass_alignment_error(T_up0_true: np.ndarray, pass_dir: Path, T_pass0_pass) -> dict | None:
    """{'deg', 'mm'}: how far a later pass's alignment onto the first is from the simulated truth
    (the object's true pose in each pass's board-up frame; includes the board poses' errors).
    `T_up0_true`: the object's true pose in the first pass's board-up frame."""
    from reconstruction.measure import true_pose_of_bop_scene

    try:
        T_upk_true, _, _ = true_pose_of_bop_scene(pass_dir)
    except (OSError, KeyError, StopIteration, ValueError):
        return None
    T_gt = T_up0_true @ np.linalg.inv(T_upk_true)
    T = np.asarray(T_pass0_pass, np.float64)
    return {"deg": float(rotation_error_deg(T[:3, :3], T_gt[:3, :3])),
            "mm": float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) * 1000)}


def scan_chamfer_mm(scan_dir: Path, result) -> dict | None:
    """Chamfer (mm, both directions) and colour error of the scan against the simulated object.

    Uses `reconstruction.evaluate` (board-up frame, the unseen bottom left out of completeness).
    """
    try:
        true_mesh, _ = true_mesh_of_bop_scene(scan_dir)
    except (OSError, KeyError, StopIteration, ValueError):
        return None
    m = result.mesh
    e = reconstruction_errors(m.vertices + m.T_up_obj[:3, 3], m.faces, m.vertex_colors, true_mesh)
    return {"scan_to_true": e["chamfer_rec_to_true_mm"]["mean"], "true_to_scan": e["chamfer_true_to_rec_mm"]["mean"],
            "mean": e["chamfer_mm"], "colour_mae_rgb": e["colour_mae_rgb"]}


def scan_simulated_object(object_name: str, work: Path, out_dir: Path, frames: int = FRAMES_PER_PASS, seed: int = 0,
                          width: int = WIDTH, height: int = HEIGHT, passes: tuple[str, ...] = PASSES,
                          board=None, voxel: float = 0.002, progress: bool = True,
                          first_pass_if_refused: bool = False) -> ScanOutcome:
    """Render every pass of `object_name` (WORK/scan_data_POSE, each `frames` frames with the same
    seed) and reconstruct them into OUT_DIR (mesh.obj, report.json, ...): the demo's simulated scan.

    `first_pass_if_refused`: when a later pass's alignment is refused (e.g. a symmetric object),
    reconstruct the first pass alone, as a user would have to, and say why in `refused_pass`
    (the scanned-model benchmark); otherwise the refusal is the caller's error."""
    t = time.perf_counter()
    dirs = [simulate_scan(Path(work) / f"scan_data_{pose}", object_name, frames, seed, width, height, pose=pose,
                          progress=progress) for pose in passes]
    render = time.perf_counter() - t
    t = time.perf_counter()
    refused = None
    try:
        out = reconstruct_scan(dirs, board, out_dir, voxel=voxel, progress=progress)
    except AppError as e:
        if not first_pass_if_refused or len(dirs) == 1:
            raise
        refused = str(e)
        out = reconstruct_scan(dirs[:1], board, out_dir, voxel=voxel, progress=progress)
    out.refused_pass = refused
    out.timings_s = {"render": render, "reconstruct": time.perf_counter() - t}
    return out
