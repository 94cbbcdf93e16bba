"""Catalogue split and procedural objects: the zero-shot guarantee lives here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.sim import catalog
from app.sim.procedural import BOX_SYMMETRY_TOL_M, KINDS, _sym_box, export_obj, generate

YCB = Path(__file__).resolve().parents[1].parent / "shared" / "objects" / "ycb"


def test_test_objects_never_in_training_lists():
    objects_dir = YCB if YCB.is_dir() else None
    train = catalog.list_objects("train", objects_dir=objects_dir)
    test = catalog.list_objects("test")
    train_names = {s.name for s in train}
    test_names = {s.name for s in test}
    assert "duck" in test_names and "duck" not in train_names
    assert not train_names & test_names
    assert all(not catalog.is_training_object(n) for n in test_names)
    assert all(catalog.is_training_object(n) for n in train_names)
    # Procedural seeds are disjoint too (same seed + kind + style would be the same object).
    seeds = lambda specs: {(s.params["kind"], s.params["seed"]) for s in specs if s.source == "procedural"}  # noqa: E731
    assert not seeds(train) & seeds(test)
    assert catalog.is_test_procedural("can", 10000, "label") and not catalog.is_test_procedural("can", 20000, "label")
    # The duck's mesh is not reachable from any training spec.
    assert not any("duck" in str(s.params.get("file", "")) + str(s.params.get("path", "")) for s in train)
    # The train preset draws only training objects.
    from app.sim.synth import PRESETS

    assert all(catalog.is_training_object(s.name) for s in PRESETS["train"].targets(objects_dir))
    assert {s.name for s in PRESETS["ycbv-like"].targets(None)} <= test_names
    assert {s.name for s in PRESETS["lmo-like"].targets(None)} <= test_names


def test_catalogue_has_both_textured_and_plain_test_objects():
    assert len(catalog.list_objects("test", textured=True)) >= 6
    assert len(catalog.list_objects("test", textured=False)) >= 5
    from app.sim.synth import PRESETS

    sym = [s for s in PRESETS["ycbv-like"].targets(None) if s.symmetries]
    assert any(s.params["kind"] == "can" for s in sym) and any(s.params["kind"] == "box" for s in sym)


@pytest.mark.parametrize("kind", KINDS)
def test_procedural_deterministic_sized_and_symmetry_rule(kind):
    a = generate(kind, 123, "label")
    b = generate(kind, 123, "label")
    c = generate(kind, 124, "label")
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices) and np.array_equal(a.texture, b.texture)
    assert not np.array_equal(a.mesh.vertices, c.mesh.vertices) or not np.array_equal(a.texture, c.texture)
    ext = a.mesh.extents
    assert 0.04 <= ext.max() <= 0.2 + 1e-6
    assert a.mesh.volume > 0  # faces point outwards
    # The catalogue's symmetry rule agrees with the generator's (a box's also depends on its extents).
    for style in ("label", "bands", "plain"):
        g = generate(kind, 5, style)
        if kind == "box":
            assert g.visual_symmetry == (_sym_box(g.mesh.extents) if style == "plain" else None)
        else:
            assert catalog._procedural_symmetry(kind, style) == g.visual_symmetry


def _rotations(sym: dict) -> np.ndarray:
    return np.array([np.reshape(m, (4, 4))[:3, :3] for m in sym["symmetries_discrete"]])


def test_box_symmetries_follow_its_extents():
    from itertools import product

    half = _rotations(_sym_box(np.array([0.05, 0.1, 0.15])))
    assert len(half) == 3 and np.allclose([np.trace(R) for R in half], -1)  # the three half turns
    for ext, n in (((0.0765, 0.0969, 0.0972), 7), ((0.1, 0.1, 0.1), 23), ((0.08, 0.09, 0.1), 3)):
        ext = np.array(ext)
        Rs = _rotations(_sym_box(ext))
        assert len(Rs) == n, ext
        corners = np.array(list(product((-1, 1), repeat=3))) * ext / 2
        for R in Rs:  # every corner lands on a corner, within the tolerance
            d = np.abs((corners @ R.T)[:, None] - corners[None]).max(-1).min(1)
            assert d.max() <= BOX_SYMMETRY_TOL_M / 2 + 1e-9
            assert np.isclose(np.linalg.det(R), 1.0) and not np.allclose(R, np.eye(3))


def test_benchmark_plain_box_declares_its_quarter_turns():
    # Regression: test_box_plain_0 is 76.5 x 96.9 x 97.2 mm, so a quarter turn about x looks the
    # same; models_info had only the three half turns and MSSD counted the turned pose as wrong.
    spec = next(s for s in catalog.list_objects("test") if s.name == "test_box_plain_0")
    visual, geometric = catalog.object_symmetries(spec)
    assert len(visual["symmetries_discrete"]) == 7 and visual == geometric
    label = next(s for s in catalog.list_objects("test") if s.name == "test_box_label_0")
    assert catalog.object_symmetries(label)[0] is None  # the print tells every turn apart


def test_export_reads_back_with_texture_in_trimesh_and_pybullet(tmp_path):
    import pybullet as p
    import trimesh

    obj = generate("can", 7, "label")
    path = export_obj(obj.mesh, obj.texture, tmp_path, "can")
    m = trimesh.load(path, force="mesh")
    assert m.visual.kind == "texture" and m.visual.material.image is not None
    assert np.allclose(m.extents, obj.mesh.extents, atol=1e-5)
    colors = m.visual.to_color().vertex_colors[:, :3]
    assert colors.std(axis=0).max() > 10  # the label is not one colour
    cid = p.connect(p.DIRECT)
    try:
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(path), physicsClientId=cid)
        body = p.createMultiBody(0, -1, vis, physicsClientId=cid)
        tex = p.loadTexture(str(tmp_path / "can.png"), physicsClientId=cid)
        p.changeVisualShape(body, -1, textureUniqueId=tex, physicsClientId=cid)
        view = p.computeViewMatrix([0.3, 0, 0.0], [0, 0, 0], [0, 0, 1])
        proj = p.computeProjectionMatrixFOV(40, 1.0, 0.01, 2.0)
        _, _, rgba, _, seg = p.getCameraImage(64, 64, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=cid)
        rgba = np.asarray(rgba).reshape(64, 64, 4)
        on = np.asarray(seg).reshape(64, 64) == body
        assert on.sum() > 100 and rgba[on][:, :3].std(axis=0).max() > 10
    finally:
        p.disconnect(cid)


def test_materialize_pybullet_data_duck_is_scaled_and_cached(tmp_path):
    spec = catalog.get_object("duck")
    path = catalog.materialize(spec, tmp_path)
    again = catalog.materialize(spec, tmp_path)
    assert path == again and path.suffix == ".obj"
    import trimesh

    m = trimesh.load(path, force="mesh")
    assert 0.05 < m.extents.max() < 0.1 and m.visual.kind == "texture"


def test_folder_errors(tmp_path):
    from app.core.errors import AppError

    with pytest.raises(AppError, match="holds no meshes"):
        catalog.folder_specs(tmp_path)
    with pytest.raises(AppError, match="does not exist"):
        catalog.folder_specs(tmp_path / "nope")
    (tmp_path / "junk.obj").write_text("this is not an obj\nf 1 2 3\n")
    spec = catalog.folder_specs(tmp_path)[0]
    with pytest.raises(AppError, match="corrupt|no valid"):
        catalog.materialize(spec, tmp_path / "cache")


def test_exported_extra_objects_are_training_folder_objects(tmp_path, capsys):
    from app.sim.export_objects import main

    paths = catalog.export_procedural_objects(tmp_path / "x", kinds=("can", "box"), per_kind=1, seed=30000)
    assert [p.name for p in paths] == ["xlabel_can_0.obj", "xlabel_box_0.obj"]
    specs = {s.name: s for s in catalog.folder_specs(tmp_path / "x")}
    assert set(specs) == {"xlabel_can_0", "xlabel_box_0"} and all(s.split == "train" for s in specs.values())
    assert all(catalog.is_training_object(n) for n in specs)
    # the same seed gives the same object; a test object's (kind, seed, style) is refused
    again = catalog.export_procedural_objects(tmp_path / "y", kinds=("can",), per_kind=1, seed=30000)
    assert again[0].read_text() == paths[0].read_text()
    with pytest.raises(catalog.AppError, match="test object"):
        catalog.export_procedural_objects(tmp_path / "z", kinds=("can",), per_kind=1, seed=10000)
    assert main([str(tmp_path / "z"), "--kinds", "can", "--per-kind", "1", "--seed", "10000"]) == 2
    assert "test object" in capsys.readouterr().out
    assert main([str(tmp_path / "w"), "--kinds", "bottle", "--per-kind", "2"]) == 0
    assert len(catalog.folder_specs(tmp_path / "w")) == 2
