"""An object library for a BOP dataset's models, registered once and cached beside it.

The `bop` runner, the benchmark and training all need the dataset's objects registered
(points, PPF table, SIFT features); this keeps that in one place. Objects are named
`obj_000001` after their BOP id.
"""

from __future__ import annotations

from pathlib import Path

from app.bop import BopDataset
from app.library.library import ObjectLibrary

CACHE_DIR = "zephyr_library"


def object_name(obj_id: int) -> str:
    return f"obj_{obj_id:06d}"


def library_for_dataset(ds: BopDataset, library_dir: Path | None = None, obj_ids=None, progress: bool = True,
                        annotate_grasps: bool = False) -> ObjectLibrary:
    """Register every model of `ds` (or `obj_ids`) not yet in `library_dir` (default DATASET/zephyr_library)."""
    from tqdm import tqdm

    from app.library.register import register_object

    library_dir = Path(library_dir) if library_dir is not None else ds.root / CACHE_DIR
    lib = ObjectLibrary(library_dir)
    todo = [o for o in (obj_ids if obj_ids is not None else ds.obj_ids) if object_name(o) not in lib]
    for obj_id in tqdm(todo, desc="register dataset models", disable=not progress or not todo):
        kwargs = {}
        if not annotate_grasps:
            kwargs["skip"] = ("grasps",)
        try:
            register_object(ds.model_path(obj_id), object_name(obj_id), library_dir, symmetries=ds.symmetries(obj_id),
                            progress=False, units="mm", **kwargs)
        except TypeError:  # a register_object without `skip`
            register_object(ds.model_path(obj_id), object_name(obj_id), library_dir, symmetries=ds.symmetries(obj_id),
                            progress=False, units="mm")
    return lib
