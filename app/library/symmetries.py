"""Object symmetries as users give them (one BOP models_info entry, mm) and as the library
manifest stores them (metres)."""

from __future__ import annotations

import numpy as np

from app.bop.io import symmetries_from_bop as _from_bop
from app.core.errors import AppError
from app.core.types import Symmetries


def symmetries_from_bop(info: dict) -> Symmetries:
    """`Symmetries` (metres) from one BOP models_info entry (millimetres).

    Accepts `symmetries_discrete` (list of 16 row-major numbers, translation in mm) and
    `symmetries_continuous` (list of {axis, offset (mm)}); other keys are ignored.
    """
    if not isinstance(info, dict):
        raise AppError("symmetries must be a JSON object like a BOP models_info entry")
    if info and all(str(k).isdigit() for k in info):
        raise AppError(
            "the symmetries JSON looks like a whole models_info.json; give one object's entry "
            '(e.g. {"symmetries_continuous": [{"axis": [0,0,1], "offset": [0,0,0]}]})'
        )
    try:
        sym = _from_bop(info)
    except (ValueError, TypeError, KeyError) as e:
        raise AppError(
            f"cannot read the symmetries ({e}); symmetries_discrete must be lists of 16 numbers "
            "and symmetries_continuous a list of {axis: [3], offset: [3]} (BOP models_info, mm)"
        ) from None
    if len(sym.continuous_axes):
        nrm = np.linalg.norm(sym.continuous_axes, axis=1, keepdims=True)
        if np.any(nrm < 1e-9):
            raise AppError("a continuous symmetry axis is zero; give a non-zero axis")
        sym = Symmetries(sym.discrete, sym.continuous_axes / nrm, sym.continuous_offsets)
    return sym


def symmetries_to_json(sym: Symmetries) -> dict:
    """Manifest form (metres): the inverse of `symmetries_from_json`."""
    return {
        "discrete": np.asarray(sym.discrete).tolist(),
        "continuous_axes": np.asarray(sym.continuous_axes).tolist(),
        "continuous_offsets": np.asarray(sym.continuous_offsets).tolist(),
    }


def symmetries_from_json(d: dict) -> Symmetries:
    return Symmetries(
        discrete=np.asarray(d.get("discrete", []), dtype=np.float64).reshape(-1, 4, 4),
        continuous_axes=np.asarray(d.get("continuous_axes", []), dtype=np.float64).reshape(-1, 3),
        continuous_offsets=np.asarray(d.get("continuous_offsets", []), dtype=np.float64).reshape(-1, 3),
    )
