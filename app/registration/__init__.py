"""Registration: a mesh becomes a library object (points, PPF table, SIFT features, grasps).
Layout and contracts: docs/design.md, "Object library"."""

from app.registration.register import RegisterReport, register_object

__all__ = ["RegisterReport", "register_object"]
