"""Read an object library folder (one sub-folder per registered object, docs/design.md).

`LibraryObject` loads the `ObjectModel` eagerly (small) and the stage extras (PPF table, SIFT
features, grasps, the trimesh mesh) only when a stage asks, so scoring never pays for SIFT.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np

from app.core.errors import AppError
from app.core.types import ObjectModel
from app.core.validate import check_object_name, mapping, number, require_keys
from app.library.mesh import load_mesh
from app.library.symmetries import symmetries_from_json

T = TypeVar("T")


@dataclass
class LibraryObject:
    """One registered object: its model now, the stage extras (PPF table, SIFT features, grasps)
    on first use."""

    name: str
    dir: Path
    model: ObjectModel
    manifest: dict
    _extras: dict = field(default_factory=dict, repr=False, compare=False)

    def extra(self, file: str, what: str, loader: Callable[[Path], T]) -> T:
        """A stage's extra (`file` in the object folder, read by that stage's `loader`), read
        once. The stage passes its own reader, so the library never imports a stage."""
        if file not in self._extras:
            path = self.dir / file
            if not path.is_file():
                raise AppError(
                    f"object '{self.name}' has no {what} ({file} is missing); register it again "
                    "(python -m app register ... --force) with a version that builds it"
                )
            self._extras[file] = loader(path)
        return self._extras[file]

    @functools.cached_property
    def mesh(self):
        """The library's copy of the mesh as a `trimesh.Trimesh` (metres, object frame)."""
        return load_mesh(self.dir / self.manifest["mesh_file"], units="m")

    @property
    def mesh_path(self) -> Path:
        return self.dir / self.manifest["mesh_file"]


class ObjectLibrary:
    """A folder of registered objects."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise AppError(f"object library {self.root} is not a folder")

    def names(self) -> list[str]:
        """Sorted names of complete objects (a folder with a manifest; partial writes are hidden)."""
        if not self.root.is_dir():
            return []
        return sorted(
            p.name
            for p in self.root.iterdir()
            if p.is_dir() and not p.name.startswith(".") and (p / "manifest.json").is_file()
        )

    def __contains__(self, name: str) -> bool:
        return (self.root / name / "manifest.json").is_file()

    def load(self, name: str) -> LibraryObject:
        check_object_name(name)
        d = self.root / name
        mf = d / "manifest.json"
        if not mf.is_file():
            have = self.names()
            listing = ", ".join(have) if have else "none"
            raise AppError(
                f"object '{name}' is not in the library {self.root} (objects: {listing}); "
                "register it with python -m app register MESH --name NAME --library DIR"
            )
        try:
            manifest = json.loads(mf.read_text())
            with np.load(d / "points.npz") as z:
                points, normals, colors = z["points"], z["normals"], z["colors"]
        except (OSError, ValueError, KeyError) as e:
            raise AppError(f"object '{name}' in {self.root} is damaged ({e}); register it again with --force") from None
        try:
            mapping(manifest, str(mf))
            require_keys(manifest, ("name", "diameter", "mesh_file"), str(mf))
            diameter = number(manifest, "diameter", str(mf), lo=0.0, lo_open=True)
            mesh_file = manifest["mesh_file"]
            if not isinstance(mesh_file, str) or Path(mesh_file).name != mesh_file or mesh_file in ("", ".", ".."):
                raise AppError(f"{mf}: 'mesh_file' must be a file name inside the object folder, got {mesh_file!r}")
        except AppError as e:
            raise AppError(f"{e}; object '{name}' is damaged: register it again with --force") from None
        model = ObjectModel(
            name=manifest["name"],
            points=points.astype(np.float32),
            normals=normals.astype(np.float32),
            colors=colors.astype(np.float32),
            diameter=diameter,
            symmetries=symmetries_from_json(manifest.get("symmetries", {})),
            mesh_path=str(d / manifest["mesh_file"]),
            has_color=bool(manifest.get("has_color", True)),
        )
        return LibraryObject(name=name, dir=d, model=model, manifest=manifest)
