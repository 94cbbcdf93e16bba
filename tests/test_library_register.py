"""Registration round-trip and its user errors, on small generated meshes."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import trimesh
from _objects import EXTENTS, SIDE_COLORS, textured_box  # noqa: E402

from app.core.errors import AppError
from app.hypotheses.ppf_model import PPFModel
from app.library import ObjectLibrary
from app.registration import register_object
from grasping.io import library_grasps

NO_EXTRAS = ("ppf", "sift", "grasps")  # registration's own steps only: keeps these tests fast


@pytest.fixture(scope="module")
def box_obj(tmp_path_factory):
    d = tmp_path_factory.mktemp("mesh")
    textured_box().export(d / "box.obj")
    return d / "box.obj"


def test_register_then_load_round_trip(box_obj, tmp_path):
    lib = tmp_path / "lib"
    rep = register_object(box_obj, "box", lib, progress=False, skip=NO_EXTRAS)
    assert {"load", "points", "diameter", "save", "total"} <= set(rep.timings_s)
    assert rep.timings_s["total"] >= rep.timings_s["points"] > 0
    library = ObjectLibrary(lib)
    assert library.names() == ["box"]
    obj = library.load("box")
    m = obj.model
    # Area 0.0236 m^2 over 7 mm voxels: a few hundred points, well under the cap.
    assert 200 < len(m.points) <= 2000
    assert m.points.dtype == np.float32 and m.has_color
    assert m.diameter == pytest.approx(float(np.linalg.norm(EXTENTS)), rel=1e-6)
    # Points on the surface, normals unit and outward (the box is centred at the origin).
    assert np.all(np.abs(m.points) <= np.asarray(EXTENTS) / 2 + 1e-3)
    assert np.allclose(np.linalg.norm(m.normals, axis=1), 1.0, atol=1e-4)
    assert np.mean(np.sum(m.points * m.normals, axis=1) > 0) > 0.99
    # Colours come from the texture: the +x side (k=1) is green.
    side = (m.points[:, 0] > EXTENTS[0] / 2 - 1e-3) & (np.abs(m.points[:, 1]) < 0.02) & (np.abs(m.points[:, 2]) < 0.015)
    assert side.sum() > 5
    assert np.allclose(np.median(m.colors[side], axis=0), SIDE_COLORS[1] / 255.0, atol=0.02)
    # The library's mesh copy is textured and in metres.
    assert obj.mesh.visual.kind == "texture"
    assert np.allclose(obj.mesh.extents, EXTENTS, atol=1e-6)
    manifest = json.loads((lib / "box" / "manifest.json").read_text())
    assert manifest["n_points"] == len(m.points) and manifest["has_color"] is True
    assert set(manifest["skipped"]) == set(NO_EXTRAS)
    # An extra that was not built says so clearly.
    with pytest.raises(AppError, match="no PPF table"):
        obj.extra("ppf.npz", "PPF table", PPFModel.load)


def test_same_seed_same_points(box_obj, tmp_path):
    a = register_object(box_obj, "a", tmp_path, progress=False, skip=NO_EXTRAS, seed=3)
    b = register_object(box_obj, "b", tmp_path, progress=False, skip=NO_EXTRAS, seed=3)
    assert a.n_points == b.n_points
    lib = ObjectLibrary(tmp_path)
    assert np.array_equal(lib.load("a").model.points, lib.load("b").model.points)


def test_colourless_mesh_registers_with_warning(tmp_path, caplog):
    mesh = trimesh.creation.box(extents=EXTENTS)
    mesh.visual = trimesh.visual.ColorVisuals(mesh)  # no colours at all
    path = tmp_path / "plain.stl"
    mesh.export(path)
    with caplog.at_level(logging.WARNING):
        rep = register_object(path, "plain", tmp_path / "lib", progress=False, skip=NO_EXTRAS)
    assert not rep.has_color
    assert any("no texture or vertex colours" in w for w in rep.warnings)
    assert "no texture or vertex colours" in caplog.text
    m = ObjectLibrary(tmp_path / "lib").load("plain").model
    assert not m.has_color and np.all(m.colors == 0)


def test_vertex_coloured_ply(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    mesh.visual.vertex_colors = np.tile([10, 120, 250, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    path = tmp_path / "ball.ply"
    mesh.export(path)
    register_object(path, "ball", tmp_path / "lib", progress=False, skip=NO_EXTRAS)
    m = ObjectLibrary(tmp_path / "lib").load("ball").model
    assert m.has_color
    assert np.allclose(m.colors, np.array([10, 120, 250]) / 255.0, atol=0.01)
    assert m.diameter == pytest.approx(0.08, rel=0.01)


def test_duplicate_name_needs_force(box_obj, tmp_path):
    register_object(box_obj, "box", tmp_path, progress=False, skip=NO_EXTRAS)
    with pytest.raises(AppError, match="already in the library.*--force"):
        register_object(box_obj, "box", tmp_path, progress=False, skip=NO_EXTRAS)
    rep = register_object(box_obj, "box", tmp_path, progress=False, skip=NO_EXTRAS, force=True, seed=1)
    assert rep.n_points > 0 and ObjectLibrary(tmp_path).names() == ["box"]


def test_unreadable_missing_degenerate_and_millimetre_meshes(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat nonsense\n\x00\x01garbage")
    with pytest.raises(AppError, match="cannot read mesh|no triangles"):
        register_object(bad, "bad", tmp_path / "lib", progress=False)
    with pytest.raises(AppError, match="does not exist"):
        register_object(tmp_path / "nope.obj", "nope", tmp_path / "lib", progress=False)
    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], faces=[[0, 1, 2]], process=False)
    flat.export(tmp_path / "flat.ply")
    with pytest.raises(AppError, match="degenerate|no triangles"):
        register_object(tmp_path / "flat.ply", "flat", tmp_path / "lib", progress=False)
    big = trimesh.creation.box(extents=(80.0, 60.0, 50.0))  # millimetres
    big.export(tmp_path / "mm.stl")
    with pytest.raises(AppError, match="millimetres.*--units mm"):
        register_object(tmp_path / "mm.stl", "mm", tmp_path / "lib", progress=False, skip=NO_EXTRAS)
    rep = register_object(tmp_path / "mm.stl", "mm", tmp_path / "lib", progress=False, skip=NO_EXTRAS, units="mm")
    assert rep.diameter == pytest.approx(float(np.linalg.norm(EXTENTS)), rel=1e-6)
    with pytest.raises(AppError, match="not allowed"):
        register_object(tmp_path / "mm.stl", "../escape", tmp_path / "lib", progress=False)
    # Nothing half-written is left behind by the failures.
    assert ObjectLibrary(tmp_path / "lib").names() == ["mm"]
    with pytest.raises(AppError, match="not in the library.*mm"):
        ObjectLibrary(tmp_path / "lib").load("box")


def test_symmetries_from_bop_entry(box_obj, tmp_path):
    info = {
        "diameter": 110.0,
        "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 10.0, 0, 0, 0, 1]],
        "symmetries_continuous": [{"axis": [0, 0, 2], "offset": [0, 0, 5.0]}],
    }
    register_object(box_obj, "sym", tmp_path, symmetries=info, progress=False, skip=NO_EXTRAS)
    sym = ObjectLibrary(tmp_path).load("sym").model.symmetries
    assert sym.discrete.shape == (1, 4, 4) and sym.discrete[0, 2, 3] == pytest.approx(0.01)
    assert np.allclose(sym.continuous_axes, [[0, 0, 1]]) and np.allclose(sym.continuous_offsets, [[0, 0, 0.005]])
    with pytest.raises(AppError, match="whole models_info"):
        register_object(box_obj, "sym2", tmp_path, symmetries={"1": info}, progress=False, skip=NO_EXTRAS)


def test_cli_register_prints_step_times(box_obj, tmp_path, capsys):
    from app.cli import main

    rc = main(
        ["register", str(box_obj), "--name", "box", "--library", str(tmp_path), "--quiet", "--skip", "sift,grasps"]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert "registered 'box'" in out and "points" in out and "total" in out and "no training" in out
    rc = main(["register", str(box_obj), "--name", "box", "--library", str(tmp_path), "--quiet"])
    assert rc == 2 and "--force" in capsys.readouterr().err


def test_grasps_file_is_validated_and_stored(box_obj, tmp_path):
    from app.core.types import Grasp
    from grasping.io import save_grasps

    T = np.eye(4)
    T[2, 3] = 0.1
    save_grasps(tmp_path / "g.json", [Grasp(T, 0.05, 0.9), Grasp(np.eye(4), 0.04, 0.5)])
    register_object(
        box_obj, "box", tmp_path / "lib", grasps_file=tmp_path / "g.json", progress=False, skip=("ppf", "sift")
    )
    grasps = library_grasps(ObjectLibrary(tmp_path / "lib").load("box"))
    assert len(grasps) == 2 and grasps[0].width == pytest.approx(0.05) and grasps[0].T_obj_grasp[2, 3] == 0.1
    (tmp_path / "bad.json").write_text('{"not": "a list"}')
    with pytest.raises(AppError, match="list of grasps"):
        register_object(
            box_obj, "box2", tmp_path / "lib", grasps_file=tmp_path / "bad.json", progress=False, skip=("ppf", "sift")
        )
    assert ObjectLibrary(tmp_path / "lib").names() == ["box"]
