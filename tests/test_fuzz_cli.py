"""Malformed input on the command line: every bad file or flag ends in one clear line, exit 2.

The CLI runs in-process (`app.cli.main`) on small generated data. A seeded generator mutates
valid inputs (camera.json, BOP files, library manifests, results CSVs, meshes, boards, images,
names, numeric flags) and each case must end with exit code 2, exactly one line on stderr that
starts with "error:" and names the file or flag, no traceback, and no file written or changed.
Valid controls run through the same harness and must pass. The cases of issue 25, one test
each, are in `test_cli_bad_inputs.py`.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest
from _cli_world import build_world, clean_error, json_edit, run_cli, write_text  # noqa: E402

SEED = int(os.environ.get("FUZZ_SEED", "25"))
"""Another seed draws other bad values: FUZZ_SEED=7 pytest tests/test_fuzz_cli.py."""
NAN = float("nan")


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return build_world(tmp_path_factory.mktemp("world"))


# ---------------------------------------------------------------- mutations
BAD_NUMBERS = ["abc", None, NAN, float("inf"), [], True]


def _camera_cases(rng: random.Random):
    """(name, mutate(camera_dict), what the message must name)."""
    for key in ("fx", "fy", "cx", "cy", "width", "height"):
        v = rng.choice(BAD_NUMBERS)
        yield f"camera.json {key}={v!r}", (lambda d, k=key, v=v: d.__setitem__(k, v)), key
        yield f"camera.json without {key}", (lambda d, k=key: d.pop(k)), key
    yield "camera.json fx<0", lambda d: d.__setitem__("fx", -rng.uniform(1, 500)), "fx"
    yield "camera.json fy=0", lambda d: d.__setitem__("fy", 0), "fy"
    yield "camera.json cx outside", lambda d: d.__setitem__("cx", rng.choice([5000.0, -40.0])), "cx"
    yield "camera.json cy outside", lambda d: d.__setitem__("cy", rng.choice([96.0, 1e6])), "cy"
    yield "camera.json depth_scale<=0", lambda d: d.__setitem__("depth_scale", rng.choice([0, -1])), "depth_scale"
    yield "camera.json size of another camera", lambda d: d.update(width=640, height=480), "camera.json"


def _gt_cases(rng: random.Random):
    def pose(edit):
        return lambda d: edit(d["0"][0])

    yield "scene_gt cam_t_m2c string", pose(lambda g: g.__setitem__("cam_t_m2c", "abc")), "cam_t_m2c"
    yield "scene_gt cam_t_m2c 2 numbers", pose(lambda g: g.__setitem__("cam_t_m2c", [1.0, 2.0])), "cam_t_m2c"
    yield "scene_gt cam_R_m2c NaN", pose(lambda g: g["cam_R_m2c"].__setitem__(rng.randrange(9), NAN)), "cam_R_m2c"
    yield "scene_gt obj_id text", pose(lambda g: g.__setitem__("obj_id", "one")), "obj_id"
    yield "scene_gt without cam_R_m2c", pose(lambda g: g.pop("cam_R_m2c")), "cam_R_m2c"
    yield "scene_gt image not a list", lambda d: d.__setitem__("0", {"obj_id": 1}), "scene_gt.json"
    yield "scene_gt key not an id", lambda d: d.__setitem__("first", []), "first"


def _scene_camera_cases(rng: random.Random):
    yield "scene_camera cam_K text", lambda d: d["0"].__setitem__("cam_K", "K"), "cam_K"
    yield "scene_camera without cam_K", lambda d: d["0"].pop("cam_K"), "cam_K"
    yield "scene_camera depth_scale text", lambda d: d["1"].__setitem__("depth_scale", "0.1"), "depth_scale"
    yield "scene_camera negative fx", lambda d: d["0"]["cam_K"].__setitem__(0, -120.0), "fx"
    yield "scene_camera cx outside", lambda d: d["1"]["cam_K"].__setitem__(2, rng.choice([640.0, -3.0])), "cx"


def _models_info_cases(rng: random.Random):
    yield "models_info without diameter", lambda d: [e.pop("diameter") for e in d.values()], "diameter"
    yield "models_info diameter text", lambda d: d["1"].__setitem__("diameter", "big"), "diameter"
    yield "models_info diameter<=0", lambda d: d["2"].__setitem__("diameter", rng.choice([0, -5.0])), "diameter"
    yield "models_info symmetry of 5 numbers", lambda d: d["1"].__setitem__("symmetries_discrete", [[1, 0, 0, 0, 1]]), \
        "symmetries_discrete"
    yield "models_info entry a list", lambda d: d.__setitem__("1", [1, 2]), "models_info.json"


def _csv_cases(rng: random.Random):
    def row(edit):
        def f(lines):
            i = rng.randrange(1, len(lines))
            cols = lines[i].split(",")
            edit(cols)
            lines[i] = ",".join(cols)
        return f

    yield "results CSV 6 columns", row(lambda c: c.pop()), "columns"
    yield "results CSV score text", row(lambda c: c.__setitem__(3, "high")), "line"
    yield "results CSV t NaN", row(lambda c: c.__setitem__(5, "nan 0 500")), "NaN"
    yield "results CSV R not a rotation", row(lambda c: c.__setitem__(4, " ".join(["2"] * 9))), "rotation"
    yield "results CSV unknown object", row(lambda c: c.__setitem__(2, "77")), "object 77"
    yield "results CSV bad header", lambda lines: lines.__setitem__(0, "scene,image,object"), "line 1"


def _manifest_cases(rng: random.Random):
    yield "manifest without diameter", lambda d: d.pop("diameter"), "diameter"
    yield "manifest diameter text", lambda d: d.__setitem__("diameter", rng.choice(["x", None])), "diameter"
    yield "manifest mesh_file outside", lambda d: d.__setitem__("mesh_file", "../../box.obj"), "mesh_file"
    yield "manifest not an object", None, "manifest.json"


def _board_cases(rng: random.Random):
    yield "board squares_x text", lambda d: d.__setitem__("squares_x", "five"), "squares_x"
    yield "board square_length inf", lambda d: d.__setitem__("square_length", float("inf")), "square_length"
    yield "board marker_length<0", lambda d: d.__setitem__("marker_length", -rng.uniform(0.001, 0.01)), "marker_length"
    yield "board squares_x 2.5", lambda d: d.__setitem__("squares_x", 2.5), "squares_x"
    yield "board legacy_pattern text", lambda d: d.__setitem__("legacy_pattern", "no"), "legacy_pattern"


def _flag_cases(rng: random.Random):
    """(command, flag, bad values) of numeric flags; one value each drawn by the seed."""
    flags = [
        ("scan", "--voxel-mm", ["0", "-2", "nan", "inf", "abc", "1e400", "100"]),
        ("scan", "--stride", ["0", "-1", "1.5", "x"]),
        ("scan", "--min-frames", ["0", "-3"]),
        ("scan", "--max-reproj-px", ["0", "-1", "nan"]),
        ("scan", "--faces", ["0", "3"]),
        ("grasp", "--pose-noise", [["-5", "-5"], ["nan", "1"], ["1", "inf"]]),
        ("grasp", "--camera-eye", [["nan", "nan", "nan"], ["0", "inf", "0"]]),
        ("grasp", "--camera-target", [["nan", "0", "0"]]),
        ("grasp", "--scenes", ["0", "-1"]),
        ("grasp", "--min-visib", ["1.5", "-0.1", "nan"]),
        ("grasp", "--distractors", [["-1", "2"], ["1", "x"]]),
        ("estimate", "--refine-top-k", ["0", "-2"]),
        ("estimate", "--align", ["-1"]),
        ("estimate", "--exact-top", ["-1", "x"]),
        ("estimate", "--depth-scale", ["0", "-1", "nan"]),
        ("bop", "--limit", ["0", "-5"]),
        ("bop", "--exact-subsets", ["-1"]),
        ("synth", "--scenes", ["0", "-1"]),
        ("synth", "--width", ["0", "8", "100000"]),
        ("board", "--dpi", ["0", "nan", "1e9"]),
        ("board", "--margin-mm", ["-1", "inf"]),
        ("view", "--port", ["0", "80", "70000", "http"]),
        ("estimate", "--seed", ["-1", str(2**64)]),
        ("grasp", "--seed", ["-7"]),
        ("synth", "--seed", ["-1", "1e3"]),
    ]
    for cmd, flag, values in flags:
        v = rng.choice(values)
        yield cmd, flag, v if isinstance(v, list) else [v]


def _base_argv(cmd: str, w: Path, c: Path) -> list:
    """A command line that is valid except for the flag the case adds."""
    return {
        "scan": ["scan", c / "scan", "--board", w / "board.json", "--out", c / "scan_out", "--quiet"],
        "grasp": ["grasp", "--library", w / "lib", "--object", "box", "--json", c / "g.json", "--quiet"],
        "estimate": ["estimate", "--library", w / "lib", "--object", "box", "--rgb", w / "rgb.png", "--depth",
                     w / "depth.png", "--camera", w / "camera.json", "--json", c / "e.json"],
        "bop": ["bop", "--dataset", w / "toy", "--method", "ppf", "--out", c / "r.csv", "--quiet"],
        "synth": ["synth", "--out", c / "synth", "--images-per-scene", "1"],
        "board": ["board", "--out", c / "b.png"],
        "view": ["view", c],
    }[cmd]


@dataclass
class Case:
    name: str
    argv: list
    mention: str
    watch: tuple


def generate_cases(w: Path, base: Path, seed: int = SEED) -> list[Case]:
    """The malformed inputs, written under `base` (one folder per case)."""
    rng = random.Random(seed)
    cases: list[Case] = []

    def folder() -> Path:
        d = base / f"case_{len(cases):03d}"
        d.mkdir(parents=True)
        return d

    def est(c, camera=None, rgb=None, library=None, obj="box"):
        return ["estimate", "--library", library or w / "lib", "--object", obj, "--rgb", rgb or w / "rgb.png",
                "--depth", w / "depth.png", "--camera", camera or w / "camera.json", "--json", c / "e.json",
                "--picture", c / "p.png"]

    for name, edit, mention in _camera_cases(rng):
        c = folder()
        shutil.copy(w / "camera.json", c / "camera.json")
        json_edit(c / "camera.json", edit)
        cases.append(Case(name, est(c, camera=c / "camera.json"), mention, (c, w)))
    for name, edit, mention in _manifest_cases(rng):
        c = folder()
        shutil.copytree(w / "lib", c / "lib")
        if name == "manifest not an object":
            (c / "lib" / "box" / "manifest.json").write_text("[1, 2]")
        else:
            json_edit(c / "lib" / "box" / "manifest.json", edit)
        cases.append(Case(name, est(c, library=c / "lib"), mention, (c, w)))
    for obj in ("../lib/box", "/etc/passwd", ".box", "box/../box", ""):
        c = folder()
        cases.append(Case(f"estimate --object {obj!r}", est(c, obj=obj), "object name", (c, w)))
    for name, data in (("rgb corrupt PNG", b"\x89PNG\r\n\x1a\n" + bytes(rng.randrange(256) for _ in range(200))),
                       ("rgb not an image", b"hello"), ("rgb truncated PNG", (w / "rgb.png").read_bytes()[:300])):
        c = folder()
        (c / "rgb.png").write_bytes(data)
        cases.append(Case(name, est(c, rgb=c / "rgb.png"), "rgb.png", (c, w)))
    c = folder()
    cases.append(Case("rgb is a folder", est(c, rgb=c), "folder", (c, w)))

    def dataset_case(name, file, edit, mention, argv_of, text=False):
        c = folder()
        shutil.copytree(w / "toy", c / "toy")
        p = c / "toy" / file
        if text:
            lines = p.read_text().splitlines()
            edit(lines)
            p.write_text("\n".join(lines) + "\n")
        else:
            json_edit(p, edit)
        cases.append(Case(name, argv_of(c), mention, (c, w)))

    def evaluate_argv(c):
        return ["evaluate", "--dataset", c / "toy", "--results", w / "gt.csv", "--json", c / "rep.json", "--quiet"]

    for name, edit, mention in _gt_cases(rng):
        dataset_case(name, "test/000001/scene_gt.json", edit, mention, evaluate_argv)
    for name, edit, mention in _scene_camera_cases(rng):
        dataset_case(name, "test/000001/scene_camera.json", edit, mention, evaluate_argv)
    for name, edit, mention in _models_info_cases(rng):
        dataset_case(name, "models/models_info.json", edit, mention, evaluate_argv)
    for name, edit, mention in _csv_cases(rng):
        c = folder()
        lines = (w / "gt.csv").read_text().splitlines()
        edit(lines)
        (c / "r.csv").write_text("\n".join(lines) + "\n")
        cases.append(Case(name, ["evaluate", "--dataset", w / "toy", "--results", c / "r.csv", "--json",
                                 c / "rep.json", "--quiet"], mention, (c, w)))
    c = folder()
    (c / "r.csv").write_bytes(bytes(rng.randrange(256) for _ in range(300)))
    cases.append(Case("results CSV binary", ["evaluate", "--dataset", w / "toy", "--results", c / "r.csv", "--quiet"],
                      "r.csv", (c, w)))

    def bop_argv(c):
        return ["bop", "--dataset", c / "toy", "--method", "ppf", "--out", c / "r.csv", "--quiet"]

    targets = [{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1}]
    for name, tg, mention in (
        ("targets object without a model", [{**targets[0], "obj_id": rng.choice([3, 9, 42])}], "object"),
        ("targets obj_id text", [{**targets[0], "obj_id": "one"}], "obj_id"),
        ("targets image not in the scene", [{**targets[0], "im_id": 7}], "image 7"),
        ("targets not a list", {"scene_id": 1}, "test_targets_bop19.json"),
    ):
        c = folder()
        shutil.copytree(w / "toy", c / "toy")
        (c / "toy" / "test_targets_bop19.json").write_text(json.dumps(tg))
        cases.append(Case(name, bop_argv(c), mention, (c, w)))
    c = folder()
    shutil.copytree(w / "toy", c / "toy")
    (c / "toy" / "models" / "obj_000002.ply").unlink()
    cases.append(Case("bop target model file missing", bop_argv(c), "obj_000002.ply", (c, w)))

    for name, make, mention in (
        ("mesh is a folder", lambda c: c, "folder"),
        ("mesh with a NaN vertex", lambda c: write_text(c / "m.obj", "v 0 0 0\nv 0.1 0 0\nv nan 0.1 0\nf 1 2 3\n"),
         "non-finite"),
        ("mesh empty file", lambda c: write_text(c / "m.obj", ""), "m.obj"),
        ("mesh garbage", lambda c: write_text(c / "m.ply", "ply\nformat nonsense\n"), "m.ply"),
        ("mesh missing", lambda c: c / "nope.obj", "does not exist"),
    ):
        c = folder()
        cases.append(Case(name, ["register", make(c), "--name", "m", "--library", c / "lib", "--quiet"], mention, (c, w)))
    for bad in ("../evil", "a/b", "-x", ".hidden"):
        c = folder()
        cases.append(Case(f"register --name {bad!r}", ["register", w / "box.obj", f"--name={bad}", "--library",
                                                         c / "lib", "--quiet"], "object name", (c, w)))

    for text in ("[1, 2]", '{"symmetries_continuous": [{"axis": "z"}]}', "{nope"):
        c = folder()
        cases.append(Case(f"register --symmetries {text}", ["register", w / "box.obj", "--name", "m", "--library",
                                                             c / "lib", "--symmetries", text, "--quiet"],
                          "symmetries", (c, w)))
    c = folder()
    (c / "w.pt").write_bytes(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64))))
    cases.append(Case("estimate --scorer a corrupt file", [*est(c), "--scorer", c / "w.pt"], "w.pt", (c, w)))

    for name, edit, mention in _board_cases(rng):
        c = folder()
        shutil.copy(w / "board.json", c / "board.json")
        json_edit(c / "board.json", edit)
        cases.append(Case(name, ["board", "--board", c / "board.json", "--out", c / "b.png"], mention, (c, w)))

    c = folder()
    cases.append(Case("scan --register with a bad name", ["scan", c / "scan", "--board", w / "board.json", "--out",
                                                          c / "out", "--register", "../x", "--library", c / "lib",
                                                          "--quiet"], "object name", (c, w)))
    c = folder()
    cases.append(Case("scan --register a name already there", ["scan", c / "scan", "--board", w / "board.json",
                                                               "--out", c / "out", "--register", "box", "--library",
                                                               w / "lib", "--quiet"], "already", (c, w)))
    c = folder()
    cases.append(Case("grasp --object outside the library", ["grasp", "--library", w / "lib", "--object", "../lib/box",
                                                             "--scenes", "1", "--quiet"], "object name", (c, w)))

    for cmd, flag, kind in (("estimate", "--json", "under a file"), ("estimate", "--picture", "a folder"),
                            ("estimate", "--out", "a file"), ("bop", "--out", "a folder"), ("scan", "--out", "a file"),
                            ("synth", "--out", "under a file"), ("grasp", "--markdown", "under a file"),
                            ("board", "--out", "a folder"), ("evaluate", "--json", "under a file")):
        c = folder()
        (c / "file").write_text("x")
        target = {"under a file": c / "file" / "x.out", "a folder": c, "a file": c / "file"}[kind]
        argv = _base_argv(cmd, w, c) if cmd != "evaluate" else ["evaluate", "--dataset", w / "toy", "--results",
                                                                 w / "gt.csv", "--quiet"]
        cases.append(Case(f"{cmd} {flag} {kind}", [*argv, flag, target], flag, (c, w)))
    for cmd, flag, values in _flag_cases(rng):
        c = folder()
        cases.append(Case(f"{cmd} {flag} {' '.join(values)}", [*_base_argv(cmd, w, c), flag, *values], flag, (c, w)))
    return cases



def controls(w: Path, base: Path) -> list[tuple[str, list, str]]:
    """(name, argv, a file the command must write) of valid runs through the same harness."""
    c = base / "controls"
    c.mkdir()
    return [
        ("board --out", ["board", "--out", c / "board.png"], c / "board.png"),
        ("board detect", ["board", "detect", c / "board.png", "--board", w / "board.json"], None),
        ("evaluate", ["evaluate", "--dataset", w / "toy", "--results", w / "gt.csv", "--json", c / "rep.json",
                      "--quiet"], c / "rep.json"),
        ("register", ["register", w / "box.obj", "--name", "box2", "--library", c / "lib", "--skip",
                      "ppf,sift,grasps", "--quiet"], c / "lib" / "box2" / "manifest.json"),
        ("register --units mm", ["register", w / "toy" / "models" / "obj_000001.ply", "--name", "obj1", "--library",
                                 c / "lib", "--units", "mm", "--skip", "ppf,sift,grasps", "--quiet"],
         c / "lib" / "obj1" / "manifest.json"),
        ("register with PPF", ["register", w / "box.obj", "--name", "box", "--library", c / "ppf_lib", "--skip",
                               "sift,grasps", "--quiet"], c / "ppf_lib" / "box" / "ppf.npz"),
        ("estimate", ["estimate", "--library", c / "ppf_lib", "--object", "box", "--method", "ppf", "--no-icp",
                      "--rgb", w / "rgb.png", "--depth", w / "depth.png", "--camera", w / "camera.json", "--json",
                      c / "e.json"], c / "e.json"),
    ]


def test_fuzz_the_command_line(world, tmp_path, capfd):
    cases = generate_cases(world, tmp_path / "cases")
    failures, figures = [], {"cases": len(cases), "clean errors": 0, "tracebacks": 0, "partial outputs": 0,
                             "not one line": 0, "controls": 0, "controls passed": 0}
    for case in cases:
        o = run_cli(case.argv, capfd, case.watch)
        bad = clean_error(o, case.mention)
        figures["tracebacks"] += "Traceback" in o.err
        figures["partial outputs"] += bool(o.changed)
        figures["not one line"] += len(o.err_lines) != 1
        figures["clean errors"] += not bad
        if bad:
            failures.append(f"{case.name}: {'; '.join(bad)}")
    for name, argv, must_write in controls(world, tmp_path):
        figures["controls"] += 1
        o = run_cli(argv, capfd)
        ok = o.rc == 0 and "Traceback" not in o.err and (must_write is None or Path(must_write).is_file())
        figures["controls passed"] += ok
        if not ok:
            failures.append(f"control {name}: exit {o.rc}, stderr {o.err_lines[-3:]}")
    with capfd.disabled():
        print("\nfuzz figures: " + ", ".join(f"{k} {v}" for k, v in figures.items()))
    assert not failures, "\n".join(failures)
    assert figures["cases"] >= 40 and figures["tracebacks"] == 0 and figures["partial outputs"] == 0


def test_the_cases_are_seeded(world, tmp_path):
    names = [c.name for c in generate_cases(world, tmp_path / "a")]
    assert names == [c.name for c in generate_cases(world, tmp_path / "b")]
