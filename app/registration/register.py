"""Register a mesh as a library object: the whole cost of a new object (no training).

Steps (each timed): load the mesh -> model points (dense samples, 7 mm voxel, cap 2000) ->
diameter -> copy of the mesh -> PPF table -> SIFT features of rendered views -> grasps. The
object folder is written through `atomic_dir`, so an interrupted registration leaves nothing
that looks complete. This is the one place that knows every stage's registration step, so it
sits above the stages (hypotheses, grasping) and the library it writes.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh.exchange.obj as tobj
from tqdm import tqdm

from app.core.errors import AppError
from app.core.io import atomic_dir, atomic_write_json
from app.core.types import ObjectModel, Symmetries
from app.core.validate import check_object_name
from app.hypotheses import ppf_model, sift
from app.library.mesh import MAX_POINTS, VOXEL_LEAF_M, load_mesh, mesh_diameter, sample_model_points
from app.library.symmetries import symmetries_from_bop, symmetries_to_json
from grasping import annotate
from grasping.io import load_grasps, save_grasps

log = logging.getLogger(__name__)

MANIFEST_VERSION = 1
EXTRAS = ("ppf", "sift", "grasps")


@dataclass
class RegisterReport:
    """What registration did, for the CLI and the manifest."""

    name: str
    dir: Path
    n_points: int
    diameter: float
    has_color: bool
    timings_s: dict[str, float] = field(default_factory=dict)
    """Step name -> seconds; 'total' is the wall time of the whole registration."""
    skipped: dict[str, str] = field(default_factory=dict)
    """Step name -> why it was skipped (on request)."""
    warnings: list[str] = field(default_factory=list)


def _export_mesh(mesh, out_dir: Path, color_source: str) -> str:
    """Write the (metres, object frame) mesh into the object folder; returns its file name.

    Textured meshes go out as OBJ + MTL + texture image (readable by trimesh, Open3D and
    PyBullet); vertex- or face-coloured and colourless ones as PLY, which keeps colours per
    vertex. Exporting (rather than copying bytes) also applies a millimetre conversion.
    """
    if color_source in ("texture", "material"):
        text, files = tobj.export_obj(mesh, include_texture=True, return_texture=True, mtl_name="mesh.mtl")
        (out_dir / "mesh.obj").write_text(text)
        for fname, data in files.items():
            (out_dir / fname).write_bytes(data)
        return "mesh.obj"
    mesh.export(str(out_dir / "mesh.ply"))
    return "mesh.ply"


def register_object(
    mesh_path: str | Path,
    name: str,
    library_dir: str | Path,
    symmetries: Symmetries | dict | None = None,
    force: bool = False,
    grasps_file: str | Path | None = None,
    seed: int = 0,
    progress: bool = True,
    units: str = "m",
    skip: tuple[str, ...] | list[str] = (),
) -> RegisterReport:
    """Register `mesh_path` as object `name` in `library_dir` (layout: docs/design.md).

    `symmetries`: a `Symmetries` or one BOP models_info entry (mm). `grasps_file`: grasps to
    store instead of annotating them (a grasps JSON, architecture-page format). `units='mm'`
    converts a millimetre mesh. `force` replaces an object of the same name. `skip`: extras
    not to build now ('ppf', 'sift', 'grasps'), e.g. for a quick look; the library reports
    them missing until the object is registered again.
    """
    t_start = time.perf_counter()
    check_object_name(name)
    library_dir = Path(library_dir)
    final = library_dir / name
    if final.exists() and not force:
        raise AppError(f"object '{name}' is already in the library {library_dir}; pass --force to replace it")
    if grasps_file is not None and not Path(grasps_file).is_file():
        raise AppError(f"grasps file {grasps_file} does not exist")
    bad_skip = set(skip) - set(EXTRAS)
    if bad_skip:
        raise AppError(f"cannot skip {sorted(bad_skip)}; skippable steps are {', '.join(EXTRAS)}")
    if isinstance(symmetries, dict):
        symmetries = symmetries_from_bop(symmetries)
    symmetries = symmetries if symmetries is not None else Symmetries()

    report = RegisterReport(name=name, dir=final, n_points=0, diameter=0.0, has_color=False)
    steps = ["imports", "load", "points", "diameter", "save", "ppf", "sift", "grasps"]
    bar = tqdm(total=len(steps), desc=f"register {name}", disable=not progress, leave=False)
    bar.set_postfix_str(steps[0])
    clock = [time.perf_counter()]

    def done(step: str) -> None:
        now = time.perf_counter()
        report.timings_s[step] = now - clock[0]
        clock[0] = now
        bar.update(1)
        i = steps.index(step)
        bar.set_postfix_str(steps[i + 1] if i + 1 < len(steps) else "done")

    try:
        import open3d  # noqa: F401  (one-off per process: timed apart so steps read true)
        import trimesh  # noqa: F401

        done("imports")
        mesh = load_mesh(mesh_path, units=units)
        done("load")
        sp = sample_model_points(mesh, seed=seed)
        if not sp.has_color:
            msg = (
                f"mesh {mesh_path} has no texture or vertex colours; the colour channels of this "
                "object will be zero and it gets no SIFT (texture) hypotheses"
            )
            log.warning(msg)
            report.warnings.append(msg)
        if sp.flipped_normals:
            report.warnings.append("the mesh's faces were wound inwards; model normals were flipped")
        done("points")
        diameter = mesh_diameter(mesh)
        done("diameter")

        with atomic_dir(final, overwrite=True) as tmp:
            mesh_file = _export_mesh(mesh, tmp, sp.color_source)
            model = ObjectModel(
                name=name,
                points=sp.points,
                normals=sp.normals,
                colors=sp.colors,
                diameter=diameter,
                symmetries=symmetries,
                mesh_path=str(final / mesh_file),
                has_color=sp.has_color,
            )
            np.savez(tmp / "points.npz", points=model.points, normals=model.normals, colors=model.colors)
            done("save")

            if "ppf" in skip:
                report.skipped["ppf"] = "on request"
            else:
                ppf_model.build_ppf_model(model, seed=seed).save(tmp / "ppf.npz")
            done("ppf")

            if "sift" in skip:
                report.skipped["sift"] = "on request"
            else:  # an untextured mesh gives an empty SIFT model with a note (the stage's rule)
                sift.build_sift_model(mesh, model, seed=seed).save(tmp / "sift.npz")
            done("sift")

            if grasps_file is not None:  # validated through the owner's reader
                save_grasps(tmp / "grasps.json", load_grasps(Path(grasps_file)))
            elif "grasps" in skip:
                report.skipped["grasps"] = "on request"
            else:
                save_grasps(tmp / "grasps.json", annotate.annotate_grasps(mesh, seed=seed))
            done("grasps")

            report.n_points = len(model.points)
            report.diameter = diameter
            report.has_color = sp.has_color
            report.timings_s["total"] = time.perf_counter() - t_start
            for step, why in report.skipped.items():
                log.info("register %s: skipped %s: %s", name, step, why)
            atomic_write_json(
                tmp / "manifest.json",
                {
                    "format_version": MANIFEST_VERSION,
                    "name": name,
                    "mesh_file": mesh_file,
                    "source_mesh": str(Path(mesh_path).resolve()),
                    "units_in": units,
                    "diameter": diameter,
                    "symmetries": symmetries_to_json(symmetries),
                    "has_color": sp.has_color,
                    "color_source": sp.color_source,
                    "n_points": len(model.points),
                    "n_dense_samples": sp.n_dense,
                    "voxel_leaf": VOXEL_LEAF_M,
                    "max_points": MAX_POINTS,
                    "seed": seed,
                    "extras": {k: (k not in report.skipped) for k in EXTRAS},
                    "skipped": report.skipped,
                    "warnings": report.warnings,
                    "timings_s": report.timings_s,
                },
            )
    finally:
        bar.close()
    report.timings_s["total"] = time.perf_counter() - t_start
    return report
