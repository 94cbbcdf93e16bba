"""A two-sided scan: the object standing, then turned over, fused into one model (`scan DIR1 DIR2`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

import reconstruction.sim_scan as sim_scan
from app.cli import main as cli
from app.core.errors import AppError
from app.geometry.board import DEFAULT_BOARD, T_up_board, load_board
from reconstruction.evaluate import reconstruction_errors
from reconstruction.scan import ScanOptions, reconstruct
from reconstruction.synthetic import procedural_object, write_synthetic_scan

SPEC = load_board(DEFAULT_BOARD)
OBJECT = procedural_object("overhang", seed=3)


def _turned_over() -> np.ndarray:
    """Upside down on the arm's top face, turned a little about the vertical."""
    flip = trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0])
    flip[2, 3] = OBJECT.bounds[1][2]
    return trimesh.transformations.rotation_matrix(0.6, [0, 0, 1]) @ flip


@pytest.fixture(scope="module")
def passes(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("two_pass")
    standing = write_synthetic_scan(root / "standing", OBJECT, SPEC, n_frames=10, seed=3, supersample=1)
    over = write_synthetic_scan(root / "over", OBJECT, SPEC, n_frames=10, seed=4, supersample=1,
                                T_world_obj=_turned_over())
    return standing, over


def _arm_underside(n: int = 400) -> np.ndarray:
    """Points on the arm's underside (z = 7 cm, facing the board in the standing pass)."""
    rng = np.random.default_rng(0)
    return np.stack([rng.uniform(-0.005, 0.04, n), rng.uniform(-0.025, 0.025, n), np.full(n, 0.07)], 1)


def _distance_mm(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    return trimesh.proximity.closest_point(mesh, points)[1] * 1000


def test_two_passes_fuse_into_one_model_with_its_underside(passes, tmp_path, capsys):
    out = tmp_path / "out"
    assert cli(["scan", str(passes[0]), str(passes[1]), "--out", str(out), "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    rep = json.loads((out / "report.json").read_text())
    assert [p["scan_dir"] for p in rep["passes"]] == [str(passes[0]), str(passes[1])]
    assert rep["passes"][1]["fitness"] >= 0.6 and rep["passes"][1]["rmse_mm"] < 2.0, rep["passes"][1]
    assert rep["passes"][1]["seen_through"] < 0.02
    assert rep["frames"]["total"] == 20 and summary["passes"][1]["alignment_fitness"] == rep["passes"][1]["fitness"]
    mesh = trimesh.load(out / "mesh.obj", force="mesh")
    T_up_obj = T_up_board(SPEC) @ np.asarray(rep["T_board_obj"])
    mesh.apply_transform(T_up_obj)  # into the standing pass's board-up frame = the object's frame
    e = reconstruction_errors(mesh.vertices, mesh.faces, np.asarray(mesh.visual.to_color().vertex_colors)[:, :3] / 255,
                              OBJECT)
    assert e["chamfer_rec_to_true_mm"]["mean"] < 1.2 and e["chamfer_true_to_rec_mm"]["mean"] < 1.2, e
    under = _distance_mm(mesh, _arm_underside())
    assert np.percentile(under, 95) < 5.0, np.percentile(under, 95)
    # what is left open (the column's foot under the board cut, small holes): 0.53 m of edges here
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    edges = mesh.edges_sorted[trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)]
    open_length = np.linalg.norm(mesh.vertices[edges[:, 0]] - mesh.vertices[edges[:, 1]], axis=1).sum()
    assert open_length < 0.8, open_length


def test_a_two_pass_scan_keeps_the_foot_that_the_turned_over_pass_saw(tmp_path):
    """The duck's rounded foot lies within the board cut (3 mm) of the first board; the turned-over
    pass sees it. Cropped at the cut, 37 % of the true surface below 6 mm lay over 2 mm from the
    scan (a flat cap, `ScanOptions.bottom_from_later_passes=False`); kept, none."""
    from scipy.spatial import cKDTree

    from reconstruction.measure import true_mesh_of_bop_scene

    dirs = [sim_scan.simulate_scan(tmp_path / f"scan_data_{p}", "duck", 12, 0, 480, 360, pose=p, progress=False)
            for p in sim_scan.PASSES]
    true_mesh, _ = true_mesh_of_bop_scene(dirs[0])
    truth, _ = trimesh.sample.sample_surface(true_mesh, 20000, seed=0)
    m = reconstruct(dirs, load_board(dirs[0] / "board.json"), ScanOptions(), progress=False).mesh
    scan, _ = trimesh.sample.sample_surface(trimesh.Trimesh(m.vertices + m.T_up_obj[:3, 3], m.faces, process=False),
                                            300000, seed=0)
    d = cKDTree(scan).query(truth[truth[:, 2] < 0.006])[0]
    assert len(d) > 500 and (d > 0.002).mean() < 0.05, (d > 0.002).mean()


def test_one_pass_misses_the_underside_that_the_second_pass_adds(passes):
    one = reconstruct(passes[0], SPEC, ScanOptions(), progress=False)
    m = one.mesh
    mesh = trimesh.Trimesh(m.vertices + m.T_up_obj[:3, 3], m.faces, process=False)
    assert np.percentile(_distance_mm(mesh, _arm_underside()), 95) > 10.0
    assert "passes" not in one.report


def test_a_second_pass_of_another_object_is_refused(passes, tmp_path):
    can = write_synthetic_scan(tmp_path / "can", procedural_object("can", seed=1), SPEC, n_frames=10, seed=4,
                               supersample=1)
    with pytest.raises(AppError, match="could not align the scan .*same object"):
        reconstruct([passes[0], can], SPEC, ScanOptions(), progress=False)


def test_the_least_contradicted_alignment_wins_over_the_best_fitting_one():
    """A turned-over pass aligned upside down fits more of the first pass (it covers the top the
    first pass saw) but puts surface where the first pass's cameras saw empty space: the numbers
    of a blob's flipped pass (fitness 0.90 / 3.5 % seen through wrong, 0.49 / 0.0 % right)."""
    from types import SimpleNamespace as NS

    from reconstruction.scan import ScanOptions, _least_contradicted

    o = ScanOptions()
    wrong, right, far = NS(fitness=0.903), NS(fitness=0.488), NS(fitness=0.388)
    assert _least_contradicted([(wrong, 0.0348), (right, 0.0), (far, 0.0143)], o)[0] is right
    # within the tolerance of the least contradicted, fitness decides (a box's twins: colour then)
    twin_a, twin_b = NS(fitness=1.0), NS(fitness=0.6)
    assert _least_contradicted([(twin_b, 0.0), (twin_a, 0.0005)], o)[0] is twin_a
    # a candidate under the fitness floor does not win on its empty free space
    assert _least_contradicted([(wrong, 0.03), (NS(fitness=0.2), 0.0)], o)[0] is wrong


def test_a_refused_later_pass_falls_back_to_the_first_pass_only_when_asked(tmp_path, monkeypatch):
    """The scanned-model benchmark reconstructs the first pass alone when the second is
    refused (and says why); the demo's scan raises the refusal."""
    calls = []
    monkeypatch.setattr(sim_scan, "simulate_scan", lambda work, *a, pose="upright", **k: Path(work))

    def reconstruct(dirs, board, out_dir, voxel=0.002, progress=True):
        calls.append(len(dirs))
        if len(dirs) > 1:
            raise AppError("the flipped pass is refused: its alignment is contradicted")
        return sim_scan.ScanOutcome(Path(out_dir) / "mesh.obj", {})

    monkeypatch.setattr(sim_scan, "reconstruct_scan", reconstruct)
    with pytest.raises(AppError, match="refused"):
        sim_scan.scan_simulated_object("duck", tmp_path, tmp_path / "out", progress=False)
    out = sim_scan.scan_simulated_object("duck", tmp_path, tmp_path / "out", progress=False, first_pass_if_refused=True)
    assert calls == [2, 2, 1] and "refused" in out.refused_pass and set(out.timings_s) == {"render", "reconstruct"}
