"""Checks of user input where it enters: command-line numbers, JSON fields, intrinsics, names.

Why one module: a bad value caught deep inside the pipeline surfaces as a Python traceback or,
worse, as a plausible wrong answer. Every reader of a file or flag calls these few checks, so
each kind of input is judged by one rule and its message names the file or flag and the fix.
Everything here raises `AppError` (or `argparse.ArgumentTypeError` for flag types, which the
CLI turns into the same one-line error).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from pathlib import Path

import numpy as np

from app.core.errors import AppError

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
"""Allowed object names: one path component, so a name can never reach outside a library."""


# ---------------------------------------------------------------- command-line flag types
def _range_text(lo, hi, lo_open: bool) -> str:
    if hi is None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if lo is None:
        return f"<= {hi:g}"
    return f"{'above' if lo_open else 'at least'} {lo:g} and at most {hi:g}"


def float_in(lo: float | None = None, hi: float | None = None, lo_open: bool = False):
    """An argparse `type=` for a finite float in [lo, hi] ((lo, hi] with `lo_open`)."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if (lo is not None and (v < lo or (lo_open and v == lo))) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be {_range_text(lo, hi, lo_open)}, got {text}")
        return v

    parse.__name__ = "number"  # argparse names the type in its own messages
    return parse


def int_in(lo: int | None = None, hi: int | None = None):
    """An argparse `type=` for an integer in [lo, hi]."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be {_range_text(lo, hi, False)}, got {text}")
        return v

    parse.__name__ = "integer"
    return parse


def one_of(*choices: str):
    """An argparse `type=` for one of the words `choices`."""

    def parse(text: str) -> str:
        if text not in choices:
            raise argparse.ArgumentTypeError(f"must be one of {', '.join(choices)}, got {text!r}")
        return text

    parse.__name__ = "word"
    return parse


finite_float = float_in()
non_negative_float = float_in(0.0)
positive_float = float_in(0.0, lo_open=True)
non_negative_int = int_in(0)
positive_int = int_in(1)
fraction = float_in(0.0, 1.0)
port_number = int_in(1024, 65535)
seed_value = int_in(0, 2**32 - 1)
"""numpy's generators refuse negative seeds and torch 64-bit overflow: one range for every --seed."""


def _writable_place(text: str, folder: bool) -> Path:
    p = Path(text)
    if p.exists() and p.is_dir() != folder:
        raise argparse.ArgumentTypeError(f"{p} is a {'file' if folder else 'folder'}; give a "
                                         f"{'folder' if folder else 'file name'}")
    a = p if folder and p.exists() else p.parent
    while not a.exists() and a != a.parent:
        a = a.parent
    if not a.is_dir():
        raise argparse.ArgumentTypeError(f"cannot write {p}: {a} is a file, not a folder")
    if not os.access(a, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"cannot write {p}: no write permission in {a}; choose another place")
    return p


def output_file(text: str) -> Path:
    """An argparse `type=` for a file to write: refused at once, not after the work it records."""
    return _writable_place(text, folder=False)


def output_folder(text: str) -> Path:
    """An argparse `type=` for a folder to write (created later, by the command)."""
    return _writable_place(text, folder=True)


# ---------------------------------------------------------------- values read from files
def mapping(value, where: str) -> dict:
    """`value` must be a JSON object (dict)."""
    if not isinstance(value, dict):
        raise AppError(f"{where}: expected a JSON object, got {type(value).__name__}")
    return value


def require_keys(d: dict, keys, where: str) -> None:
    missing = [k for k in keys if k not in d]
    if missing:
        raise AppError(f"{where}: missing key{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))}")


def number(d: dict, key: str, where: str, lo: float | None = None, lo_open: bool = False,
           hi: float | None = None, integer: bool = False, default=None) -> float:
    """`d[key]` as a finite float (or int) in range; `default` where the key may be absent."""
    if key not in d:
        if default is not None:
            return default
        raise AppError(f"{where}: missing key {key!r}")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise AppError(f"{where}: {key!r} must be a number, got {json_repr(v)}")
    if integer and not float(v).is_integer():
        raise AppError(f"{where}: {key!r} must be an integer, got {v}")
    v = int(v) if integer else float(v)
    if not math.isfinite(v):
        raise AppError(f"{where}: {key!r} must be finite, got {v}")
    if (lo is not None and (v < lo or (lo_open and v == lo))) or (hi is not None and v > hi):
        raise AppError(f"{where}: {key!r} must be {_range_text(lo, hi, lo_open)}, got {v}")
    return v


def numbers(d: dict, key: str, where: str, size: int) -> np.ndarray:
    """`d[key]` as a flat float64 array of `size` finite numbers."""
    if key not in d:
        raise AppError(f"{where}: missing key {key!r}")
    v = d[key]
    flat = _flatten(v) if isinstance(v, (list, tuple)) else None
    a = np.asarray(flat, dtype=np.float64) if flat is not None else None
    if a is None or a.size != size:
        raise AppError(f"{where}: {key!r} must be a list of {size} numbers, got {json_repr(v)}")
    if not np.isfinite(a).all():
        raise AppError(f"{where}: {key!r} holds NaN or infinite values")
    return a


def _flatten(v) -> list | None:
    """The numbers of a (nested) JSON list in order, or None where anything else is in it."""
    out: list = []
    stack = [iter(v)]
    while stack:
        for x in stack[-1]:
            if isinstance(x, (list, tuple)):
                stack.append(iter(x))
                break
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                return None
            out.append(x)
        else:
            stack.pop()
    return out


def json_repr(v) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def check_intrinsics(K, width: int, height: int, where: str) -> None:
    """A 3x3 `K` with finite positive focal lengths and its principal point inside the image.

    A negative or zero focal length flips or collapses the projection, and a principal point
    far outside the image puts the optical axis off the sensor: either gives poses that look
    plausible and are wrong, so they are refused here instead of being estimated with.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    for name, v in (("fx", fx), ("fy", fy)):
        if not (math.isfinite(v) and v > 0):
            raise AppError(f"{where}: focal length {name} = {v} must be a finite positive number of pixels")
    if width <= 0 or height <= 0:
        raise AppError(f"{where}: image size {width}x{height} must be positive")
    for name, v, n in (("cx", cx, width), ("cy", cy, height)):
        if not (math.isfinite(v) and -0.5 <= v <= n - 0.5):
            raise AppError(f"{where}: principal point {name} = {v} lies outside the {width}x{height} image "
                           f"(it must be within 0-{n - 1}); check the camera file")


def check_object_name(name) -> str:
    """A library object name: one folder name, never a path (no '/', '..', leading dot)."""
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise AppError(
            f"object name {name!r} is not allowed; use letters, digits, '_', '-' or '.' "
            "(starting with a letter or digit)"
        )
    return name


_warned: set[str] = set()


def warn(message: str) -> None:
    """One 'warning: ...' line on stderr, once per message and process."""
    if message not in _warned:
        _warned.add(message)
        print(f"warning: {message}", file=sys.stderr)
