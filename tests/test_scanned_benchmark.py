"""The scanned-model benchmark (issue 20): a dataset's objects through their own simulated scans,
placed in the true object's frame, and `benchmark --models scanned|both` rows beside the true ones.

A tiny dataset: the simulator's scan preset of one catalogue box (1 scene, 2 images, 320x240),
which is a BOP dataset with objects.json and ground truth like the benchmark's. The scan is one
8-frame pass at 320x240 (the demo's two 24-frame passes at 640x480 take minutes); registration
without SIFT and grasps.
"""

import json

import numpy as np
import pytest

from app.bop import BopDataset
from app.library import ObjectLibrary
from app.studies import benchmark as B
from app.studies.bop_runner import library_name, prepare_library
from app.studies.scanned_library import ScanSettings, build_scanned_library, figures_path

SETTINGS = ScanSettings(frames=8, width=320, height=240, passes=("upright",), skip=("sift", "grasps"))
SPEC = B.BenchSpec("scan-like", "scan", 1, 2, 5, 1, {})


def _make(spec, out_dir, scenes, images_per_scene):
    from app.sim.synth import synthesize

    synthesize("scan", out_dir, scenes=scenes, images_per_scene=images_per_scene, seed=spec.seed, width=320,
               height=240, scan_object="test_box_label_0", progress=False)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("scanned")
    ds_dir = B.ensure_dataset(SPEC, root / "datasets", False, False, _make)
    prepare_library(BopDataset(ds_dir), [1], ds_dir / "library", progress=False, skip=("sift", "grasps"))
    lib = B.scanned_library_dir(ds_dir, SETTINGS)
    figures = build_scanned_library(ds_dir, lib, SETTINGS, progress=False)
    return root, ds_dir, lib, figures


def test_scanned_library_registers_each_object_in_the_true_frame(world):
    _, ds_dir, lib, figures = world
    assert library_name(1) in ObjectLibrary(lib)
    f = figures[1]
    assert f["object"] == "test_box_label_0" and f["refused_pass"] is None
    assert f["chamfer_mm"]["scan_to_true"] < 2.0
    # the registered mesh lies on the dataset's own model (its frame, not the scan's)
    assert f["frame_check_mm"]["scan_to_true"] < 3.0 and f["frame_check_mm"]["centroid_offset"] < 8.0
    obj = ObjectLibrary(lib).load(library_name(1))
    true = ObjectLibrary(ds_dir / "library").load(library_name(1))
    assert np.linalg.norm(obj.model.points.mean(0) - true.model.points.mean(0)) < 0.008
    assert abs(obj.model.diameter - true.model.diameter) < 0.01
    assert json.loads(figures_path(lib).read_text())["1"]["settings_key"] == SETTINGS.key()
    # a second build skips what is registered with the same settings
    manifest = lib / library_name(1) / "manifest.json"
    before = manifest.stat().st_mtime_ns
    assert build_scanned_library(ds_dir, lib, SETTINGS, progress=False)[1]["seconds"] == f["seconds"]
    assert manifest.stat().st_mtime_ns == before


def test_benchmark_with_scanned_models_writes_rows_beside_the_true_ones(world):
    root, _, lib, _ = world
    out = root / "rep"
    kw = dict(datasets_dir=root / "datasets", benchmarks=(SPEC,), make_dataset=_make, methods=("ppf",), sweep=(),
              n_pictures=0, progress=False, scan_settings=SETTINGS)
    rep = B.run_benchmark(out, models="both", **kw)
    r = rep["benchmarks"]["scan-like"]
    s = r["scanned"]
    assert s["library"] == str(lib) and s["scans"]["1"]["object"] == "test_box_label_0"
    assert r["methods"]["ppf"]["AR"] is not None and s["methods"]["ppf"]["AR"] is not None
    assert s["ratio_to_true"]["ppf"] == pytest.approx(s["methods"]["ppf"]["AR"] / r["methods"]["ppf"]["AR"])
    runs = sorted(p.name for p in (out / "runs").iterdir())
    caches = sorted(p.name for p in (out / "cache").iterdir())
    key = SETTINGS.key()
    assert runs == caches == ["scan-like", f"scan-like-scanned-{key}"]
    md = (out / "report.md").read_text()
    assert "\n| ppf (scanned) |" in md and "\n| ppf |" in md and "Scanned models" in md
    # scanned only (another report folder): the scanned rows alone, the same AR
    rep2 = B.run_benchmark(root / "rep2", models="scanned", **{**kw, "datasets_dir": root / "datasets"})
    r2 = rep2["benchmarks"]["scan-like"]
    assert r2["methods"] == {} and "ratio_to_true" in r2["scanned"]
    assert r2["scanned"]["methods"]["ppf"]["AR"] == s["methods"]["ppf"]["AR"]
    md2 = (root / "rep2" / "report.md").read_text()
    assert "\n| ppf (scanned) |" in md2 and "\n| ppf |" not in md2


def test_the_benchmark_scans_with_the_seed_it_is_given(tmp_path, monkeypatch):
    # another scan seed draws other scans of the same objects: how far the scanned rows move
    # with the scan alone (docs/notes/reconstruction.md, twenty-fifth session)
    from app.cli import main

    seen = {}

    def fake_run(out, **kw):
        seen.update(kw)
        (out / "report.md").parent.mkdir(parents=True, exist_ok=True)
        (out / "report.md").write_text("report\n")
        return {"seconds": 0.0}

    monkeypatch.setattr(B, "run_benchmark", fake_run)
    assert main(["benchmark", "--out", str(tmp_path / "a"), "--models", "scanned", "--scan-seed", "3"]) == 0
    assert seen["scan_settings"] == ScanSettings(seed=3) and seen["scan_settings"].key() != ScanSettings().key()
    seen.clear()
    assert main(["benchmark", "--out", str(tmp_path / "b"), "--models", "scanned", "--scan-frames", "8"]) == 0
    assert seen["scan_settings"] == ScanSettings(frames=8)
    seen.clear()
    assert main(["benchmark", "--out", str(tmp_path / "c"), "--models", "scanned"]) == 0
    assert "scan_settings" not in seen
