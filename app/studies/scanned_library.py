"""A benchmark dataset's objects through their own scans: the library of scanned models.

For every object of a BOP dataset made by our simulator (its `objects.json` names the catalogue
object of each obj id): the demo's simulated two-sided scan (`reconstruction.sim_scan`: the same
frames per pass, resolution, upright + flipped passes), its reconstruction (the first pass alone
where the second pass's alignment is refused, recorded as `refused_pass`), the scanned mesh moved
into the TRUE object's frame with the scan's ground truth `T_true_scan` (so that a pose of the
scanned model compares directly with the dataset's ground truth, and the dataset's symmetries
apply), registered under `library_name(obj_id)`. The benchmark then rates its scenes with these
models and scores the poses against the dataset's true models (`python -m app benchmark --models
scanned`).

Beside the library LIB: `LIB_scans.json` (per object: the scan settings, the Chamfer and colour
figures of the scan, the alignment of its passes, the registered model's size, timings) and
`LIB_scans/obj_XXXXXX/` (the scan's outputs: mesh.obj in the scan's frame, mesh_true_frame.obj,
report.json, preview.png). Objects already registered with the same scan settings are skipped, so
an interrupted build resumes.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from app.bop import BopDataset
from app.core.errors import AppError
from app.core.io import atomic_write_json, to_jsonable
from app.library import ObjectLibrary
from app.registration import register_object
from app.studies.bop_runner import library_name
from reconstruction.mesh import mesh_in_frame, write_obj
from reconstruction.sim_scan import FRAMES_PER_PASS, HEIGHT, PASSES, WIDTH, scan_simulated_object

SCAN_VERSION = 11
"""Part of the settings key: raised when the scan or its placement changes for the same settings
(2: a later pass's alignment chosen among the shape's turns by colour, `scan._turn_by_colour`;
3: the least contradicted alignment first, `scan._least_contradicted`; 4: the pass alignment's
RANSAC on one thread; 5: the passes' surfaces facing their cameras and ICP pairing only points
that face alike, `reconstruction.align.oriented_icp`; 6: each texel coloured from the frames,
`mesh.bake_texture`'s `texel_colours`; 7: the colour turn taken below 0.75 x the geometric
residual, not 0.6, `scan.ScanOptions.colour_ratio`; 8: a later pass moved onto both boards,
`scan._rest_on_boards`; 9: turned-over starts for the pass alignment,
`align.PartialScanAligner.flip_starts`; 10: a several-pass scan keeps the band within `z_cut` of the
first board, `scan.ScanOptions.bottom_from_later_passes`; 11: frames with a saturated board white
coloured with their exposure fitted to the others', `fusion.vertex_colours_from_frames`)."""

PASS_FIGURES = ("fitness", "rmse_mm", "seen_through", "turned_by_colour", "colour_residual_geometric",
                "colour_residual", "rested_mm", "gt_error")
"""What LIB_scans.json keeps of each pass's alignment (`scan.reconstruct`'s report; gt_error: against
the simulated truth, `sim_scan.pass_alignment_error`)."""


@dataclass(frozen=True)
class ScanSettings:
    """How each object is scanned (the demo's defaults)."""

    frames: int = FRAMES_PER_PASS
    """Frames per pass."""
    seed: int = 0
    width: int = WIDTH
    height: int = HEIGHT
    passes: tuple[str, ...] = PASSES
    voxel: float = 0.002
    skip: tuple[str, ...] = ("grasps",)
    """Registration extras not built (the benchmark does not grasp)."""

    def key(self) -> str:
        d = {**asdict(self), "version": SCAN_VERSION}
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]


def figures_path(library: Path) -> Path:
    return Path(library).parent / f"{Path(library).name}_scans.json"


def scans_dir(library: Path) -> Path:
    return Path(library).parent / f"{Path(library).name}_scans"


def _catalogue_names(ds: BopDataset) -> dict[int, str]:
    f = ds.root / "objects.json"
    if not f.is_file():
        raise AppError(f"{ds.root} has no objects.json: only datasets made by `python -m app synth` name the catalogue "
                       "object behind each obj id, which the scanned-model benchmark scans")
    return {int(k): v["name"] for k, v in json.loads(f.read_text()).items()}


def frame_check_mm(mesh_true_frame, model_path: Path, n: int = 20000, seed: int = 0) -> dict:
    """Mean distance (mm) between the scanned mesh in the true frame and the dataset's model
    (PLY in mm), both ways, on surface samples: small only if the scan sits in the true frame."""
    import trimesh
    from scipy.spatial import cKDTree

    true = trimesh.load(model_path, force="mesh", process=False)
    true.apply_scale(0.001)
    scan = trimesh.Trimesh(mesh_true_frame.vertices, mesh_true_frame.faces, process=False)
    rng = np.random.default_rng(seed)
    a = trimesh.sample.sample_surface(scan, n, seed=int(rng.integers(1 << 31)))[0]
    b = trimesh.sample.sample_surface(true, n, seed=int(rng.integers(1 << 31)))[0]
    d_ab = cKDTree(b).query(a)[0]
    d_ba = cKDTree(a).query(b)[0]
    return {"scan_to_true": float(d_ab.mean() * 1000), "true_to_scan": float(d_ba.mean() * 1000),
            "centroid_offset": float(np.linalg.norm(a.mean(0) - b.mean(0)) * 1000)}


def build_scanned_library(dataset_dir: Path | str, out_library: Path | str, settings: ScanSettings = ScanSettings(),
                          obj_ids: list[int] | None = None, progress: bool = True) -> dict:
    """Scan, reconstruct, place in the true frame and register every object of `dataset_dir`
    (or `obj_ids`) into `out_library`; returns {obj_id: figures} (also LIB_scans.json).

    A scan that fails (e.g. a pass whose alignment is refused) raises an AppError naming the
    object; the objects finished before it stay registered.
    """
    from tqdm import tqdm

    ds = BopDataset(dataset_dir)
    names = _catalogue_names(ds)
    obj_ids = sorted(obj_ids if obj_ids is not None else ds.obj_ids)
    for o in obj_ids:
        if o not in names:
            raise AppError(f"object {o} of {ds.root} is not in its objects.json")
    out_library = Path(out_library)
    lib = ObjectLibrary(out_library)
    fig_file = figures_path(out_library)
    figures = {int(k): v for k, v in json.loads(fig_file.read_text()).items()} if fig_file.is_file() else {}
    key = settings.key()
    todo = [o for o in obj_ids if not (library_name(o) in lib and figures.get(o, {}).get("settings_key") == key)]
    bar = tqdm(total=len(obj_ids), initial=len(obj_ids) - len(todo), desc="scanned library", unit="obj",
               disable=not progress)
    for obj_id in todo:
        name = names[obj_id]
        bar.set_postfix_str(name)
        t0 = time.perf_counter()
        out_dir = scans_dir(out_library) / library_name(obj_id)
        out_library.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(prefix=f".scan_{library_name(obj_id)}_", dir=out_library.parent))
        try:
            # a refused later pass (e.g. a symmetric object): the first pass alone, recorded in the figures
            scan = scan_simulated_object(name, work, out_dir, settings.frames, settings.seed, settings.width,
                                         settings.height, settings.passes, voxel=settings.voxel, progress=False,
                                         first_pass_if_refused=True)
        except AppError as e:
            raise AppError(f"scanning object {obj_id} ('{name}') of {ds.root} failed: {e}") from None
        finally:
            shutil.rmtree(work, ignore_errors=True)
        if scan.T_true_scan is None or scan.mesh is None:
            raise AppError(f"the simulated scan of '{name}' has no ground truth to place it in the true frame")
        mesh_true = mesh_in_frame(scan.mesh, scan.T_true_scan)
        mesh_path = out_dir / "mesh_true_frame.obj"
        write_obj(mesh_path, mesh_true, texture_name="mesh_true_frame_texture.png")
        t_reg = time.perf_counter()
        reg = register_object(mesh_path, library_name(obj_id), out_library, symmetries=ds.symmetries(obj_id),
                              force=True, seed=0, progress=False, units="m", skip=settings.skip)
        figures[obj_id] = {
            "object": name, "settings": asdict(settings), "settings_key": key,
            "chamfer_mm": scan.chamfer_mm, "frame_check_mm": frame_check_mm(mesh_true, ds.model_path(obj_id)),
            "passes": [{k: p.get(k) for k in PASS_FIGURES} for p in scan.report.get("passes", [])],
            "refused_pass": scan.refused_pass,
            "frames": scan.report.get("frames"),
            "n_points": reg.n_points, "diameter_mm": reg.diameter * 1000,
            "true_diameter_mm": float(ds.models_info[obj_id]["diameter"]) * 1000,
            "T_true_scan": scan.T_true_scan,
            "seconds": {**scan.timings_s, "register": time.perf_counter() - t_reg, "total": time.perf_counter() - t0},
        }
        atomic_write_json(fig_file, to_jsonable({str(k): v for k, v in sorted(figures.items())}))
        bar.update(1)
    bar.close()
    return {o: figures[o] for o in obj_ids}
