"""Object library: register a mesh (points, normals, colours, diameter, PPF, SIFT, grasps) and
read it back. Layout and contracts: docs/design.md, "Object library"."""

from app.library.library import LibraryObject, ObjectLibrary
from app.library.register import RegisterReport, register_object, symmetries_from_bop

__all__ = ["LibraryObject", "ObjectLibrary", "RegisterReport", "register_object", "symmetries_from_bop"]
