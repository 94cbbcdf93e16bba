"""Object library: read registered objects back (model points now, stage extras on demand).
Layout and contracts: docs/design.md, "Object library"; writing one is `app.registration`."""

from app.library.library import LibraryObject, ObjectLibrary
from app.library.symmetries import symmetries_from_bop

__all__ = ["LibraryObject", "ObjectLibrary", "symmetries_from_bop"]
