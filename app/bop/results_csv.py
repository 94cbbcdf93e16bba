"""BOP results CSV: `scene_id,im_id,obj_id,score,R,t,time` (R row-major 9 numbers, t in mm)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.io import atomic_write_text

HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass(frozen=True)
class ResultRow:
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_cam_obj: np.ndarray
    """(4, 4) metres."""
    time: float
    """Seconds for the whole image (the same on every row of one image), -1 if unknown."""


def format_row(r: ResultRow) -> str:
    R = " ".join(f"{x:.8f}" for x in np.asarray(r.T_cam_obj)[:3, :3].reshape(-1))
    t = " ".join(f"{x:.4f}" for x in np.asarray(r.T_cam_obj)[:3, 3] * 1000.0)
    return f"{r.scene_id},{r.im_id},{r.obj_id},{r.score:.6g},{R},{t},{r.time:.4f}"


def save_results_csv(path: Path, rows: list[ResultRow]) -> None:
    atomic_write_text(Path(path), "\n".join([HEADER] + [format_row(r) for r in rows]) + "\n")


def parse_line(line: str, lineno: int, path: Path) -> ResultRow:
    where = f"{path}, line {lineno}"
    parts = line.strip().split(",")
    if len(parts) != 7:
        raise AppError(f"{where}: expected 7 columns ({HEADER}), got {len(parts)}")
    try:
        scene_id, im_id, obj_id = int(parts[0]), int(parts[1]), int(parts[2])
        score = float(parts[3])
        R = np.array([float(x) for x in parts[4].split()], dtype=np.float64)
        t = np.array([float(x) for x in parts[5].split()], dtype=np.float64)
        time = float(parts[6])
    except ValueError as e:
        raise AppError(f"{where}: cannot parse a number ({e})") from None
    if R.size != 9 or t.size != 3:
        raise AppError(f"{where}: R needs 9 numbers and t 3 numbers (space separated), got {R.size} and {t.size}")
    if not (np.isfinite(R).all() and np.isfinite(t).all() and math.isfinite(score) and math.isfinite(time)):
        raise AppError(f"{where}: NaN or infinite value")
    R = R.reshape(3, 3)
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise AppError(f"{where}: R is not a rotation matrix (R R^T != I or det < 0)")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t / 1000.0
    return ResultRow(scene_id, im_id, obj_id, score, T, time)


def load_results_with_lines(path: Path) -> list[tuple[int, ResultRow]]:
    """Rows with their 1-based line numbers, so later checks can name the line too."""
    path = Path(path)
    if not path.is_file():
        raise AppError(f"results file {path} not found")
    rows = []
    with open(path, encoding="utf-8", errors="replace") as f:  # a binary file fails as unparsable lines
        for lineno, line in enumerate(f, start=1):
            if not line.strip():
                continue
            if lineno == 1 and line.strip().startswith("scene_id"):
                if line.strip().replace(" ", "") != HEADER:
                    raise AppError(f"{path}, line 1: header must be '{HEADER}'")
                continue
            rows.append((lineno, parse_line(line, lineno, path)))
    return rows


def load_results_csv(path: Path) -> list[ResultRow]:
    return [row for _, row in load_results_with_lines(path)]
