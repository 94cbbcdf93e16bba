"""The small world the command-line tests mutate, and the harness that runs the CLI on it.

Shared by `test_fuzz_cli.py` (seeded mutations) and `test_cli_bad_inputs.py` (the cases of
issue 25, one by one): both check the same contract, so they judge an outcome the same way.
"""

from __future__ import annotations

import json
import shutil
import sys
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from _objects import textured_box  # noqa: E402

from app.bop import BopDataset, ResultRow, save_results_csv
from app.bop import io as bio
from app.cli import main
from app.evaluation.toy import K_TOY, write_toy_dataset
from app.registration import register_object

ROOT = Path(__file__).resolve().parents[1]
BOARD = ROOT / "assets" / "boards" / "charuco_5x7.json"


def build_world(w: Path) -> Path:
    """A registered box, a toy BOP set with its ground truth as results, one frame with its
    camera.json, and a board, under `w`."""
    textured_box().export(w / "box.obj")
    register_object(w / "box.obj", "box", w / "lib", skip=("ppf", "sift", "grasps"), progress=False)
    toy = write_toy_dataset(w / "toy", n_images=2, seed=0)
    ds = BopDataset(toy)
    rows = [ResultRow(1, im, g.obj_id, 1.0, g.T_cam_obj, 0.5) for im in range(2) for g in ds.gt("test", 1, im)]
    save_results_csv(w / "gt.csv", rows)
    sd = toy / "test" / "000001"
    shutil.copy(sd / "rgb" / "000000.png", w / "rgb.png")
    shutil.copy(sd / "depth" / "000000.png", w / "depth.png")
    scale = bio.load_scene_camera(sd / "scene_camera.json")[0]["depth_scale"]
    K = K_TOY
    (w / "camera.json").write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                                               "width": 128, "height": 96, "depth_scale": scale}))
    shutil.copy(BOARD, w / "board.json")
    return w


def snapshot(*roots: Path) -> dict:
    """Every file under `roots` with its size and mtime: a written or touched file shows up."""
    out = {}
    for r in roots:
        for p in Path(r).rglob("*"):
            if p.is_file():
                st = p.stat()
                out[str(p)] = (st.st_size, st.st_mtime_ns)
    return out


@dataclass
class Outcome:
    rc: int
    out: str
    err: str
    changed: list = field(default_factory=list)

    @property
    def err_lines(self) -> list[str]:
        return [line for line in self.err.splitlines() if line.strip()]


def run_cli(argv: list, capfd, watch: tuple = ()) -> Outcome:
    """`python -m app ...` in-process; fd-level capture, so C libraries' own prints count too."""
    before = snapshot(*watch)
    capfd.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # must not happen: main returns its code
        rc = f"SystemExit({e.code})"
    except Exception as e:  # noqa: BLE001 - an escaped exception is what the fuzz counts
        rc = "exception"
        print("".join(traceback.format_exception(e)), file=sys.stderr)
    cap = capfd.readouterr()
    after = snapshot(*watch)
    changed = sorted(p for p in after if before.get(p) != after[p])
    return Outcome(rc, cap.out, cap.err, changed)


def clean_error(o: Outcome, mention: str) -> list[str]:
    """What is wrong with an error outcome (empty: a clear one-line error, nothing written)."""
    bad = []
    if o.rc != 2:
        bad.append(f"exit {o.rc}, not 2")
    if "Traceback" in o.err:
        bad.append("traceback")
    if len(o.err_lines) != 1 or not o.err_lines[0].startswith("error: "):
        bad.append(f"stderr is not one 'error:' line: {o.err_lines[:3]}")
    elif mention.lower() not in o.err_lines[0].lower():
        bad.append(f"message does not name {mention!r}: {o.err_lines[0]}")
    if o.changed:
        bad.append(f"left output behind: {o.changed[:3]}")
    return bad


def json_edit(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def write_text(path: Path, text: str) -> Path:
    path.write_text(text)
    return path
