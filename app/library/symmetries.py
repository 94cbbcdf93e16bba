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


MAX_SYM_DISC_STEP = 0.01
"""The toolkit's `max_sym_disc_step` for discretising continuous symmetries."""


def _axis_angle_matrix(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(A,) angles about one axis (normalised here) -> (A, 3, 3) rotation matrices (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    s = np.sin(angles)[:, None, None]
    c = np.cos(angles)[:, None, None]
    return np.eye(3)[None] * c + s * Kx[None] + (1.0 - c) * np.outer(a, a)[None]


def symmetry_transforms(symmetries: Symmetries | None, max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> np.ndarray:
    """All symmetry transforms of an object as (S, 4, 4) in the object frame (metres).

    As `misc.get_symmetry_transformations`: the identity plus the discrete symmetries, each
    combined with every step of each discretised continuous symmetry
    (ceil(pi / max_sym_disc_step) steps of 2 pi / count, step 0 = identity, so the identity is
    always included). Continuous step: R about the axis, t = -R offset + offset; combined:
    R = R_c R_d, t = R_c t_d + t_c.
    """
    disc = [np.eye(4)]
    if symmetries is not None:
        disc += [np.asarray(T, dtype=np.float64) for T in symmetries.discrete]
    disc = np.stack(disc)  # (D, 4, 4)
    cont = []
    if symmetries is not None:
        for axis, offset in zip(symmetries.continuous_axes, symmetries.continuous_offsets, strict=True):
            n = int(np.ceil(np.pi / max_sym_disc_step))
            R = _axis_angle_matrix(axis, np.arange(n) * (2.0 * np.pi / n))
            T = np.tile(np.eye(4), (n, 1, 1))
            T[:, :3, :3] = R
            T[:, :3, 3] = -R @ np.asarray(offset, dtype=np.float64) + offset
            cont.append(T)
    if not cont:
        return disc
    cont = np.concatenate(cont)  # (C, 4, 4)
    # Order as the toolkit: for each discrete, for each continuous.
    return np.einsum("cij,djk->dcik", cont, disc).reshape(-1, 4, 4)
