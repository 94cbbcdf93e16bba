"""Extra procedural training objects as mesh folders (see `catalog.export_procedural_objects`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.core.errors import AppError
from app.sim.catalog import export_procedural_objects


def main(argv: list[str] | None = None) -> int:
    """`python -m app.sim.export_objects OUT [--kinds ...] [--style S] [--per-kind N] [--seed S]`."""
    p = argparse.ArgumentParser(prog="python -m app.sim.export_objects",
                                description="write extra procedural training objects (OUT/NAME/NAME.obj) for "
                                            "`python -m app synth --preset train --objects OUT`")
    p.add_argument("out", type=Path)
    p.add_argument("--kinds", nargs="+", default=["can", "bottle", "box"])
    p.add_argument("--style", default="label")
    p.add_argument("--per-kind", type=int, default=8)
    p.add_argument("--seed", type=int, default=30000, help="seed of the first object, one more per object")
    a = p.parse_args(argv)
    try:
        paths = export_procedural_objects(a.out, tuple(a.kinds), a.style, a.per_kind, a.seed)
    except AppError as err:
        print(f"error: {err}")
        return 2
    print(f"wrote {len(paths)} objects to {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
