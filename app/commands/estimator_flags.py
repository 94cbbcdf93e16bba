"""The estimator's flags: one set for every command that estimates.

`estimate`, `bop`, `benchmark`, `grasp` and `run_demo.py` call `add_estimator_flags`, so the
flags have the same names, defaults, help and checks everywhere. The configuration flags are
generated from `EstimatorConfig`'s fields (`app.core.flags`; a field's flag lives in its
metadata, `app.estimation.config`); `--preset`, `--method` and `--scorer` are added here.
`estimator_config(args)` is the preset changed by the flags that were given.
"""

from __future__ import annotations

import argparse
from pathlib import Path

GROUP_TITLE = "estimator (the same flags in estimate, bop, benchmark, grasp and run_demo.py)"


def add_estimator_flags(parser: argparse.ArgumentParser, method: bool = True):
    """The estimator's flags on `parser`, in their own group; `method=False` leaves out `--method`
    (a command that runs several methods names them its own way). Returns the group."""
    from app.core.flags import add_flags
    from app.estimation.config import DEFAULT_METHOD, METHODS, PRESETS, EstimatorConfig

    g = parser.add_argument_group(GROUP_TITLE)
    g.add_argument("--preset", choices=tuple(PRESETS), default=argparse.SUPPRESS, metavar="NAME",
                   help="start from a named configuration, which the flags below change: "
                        + "; ".join(f"{name} = {text}" for name, (_, text) in PRESETS.items()) + " (default: default)")
    if method:
        g.add_argument("--method", choices=METHODS, default=argparse.SUPPRESS, metavar="METHOD",
                       help=f"hypothesis sources + rater, one of {', '.join(METHODS)} (default: {DEFAULT_METHOD})")
    g.add_argument("--scorer", "--weights", dest="scorer", type=Path, default=argparse.SUPPRESS, metavar="PATH",
                   help="scorer weights for the +zephyr methods (default: the shipped assets/scorer/zephyr_scorer.pt)")
    add_flags(g, EstimatorConfig())
    return g


def estimator_config(args: argparse.Namespace):
    """The `EstimatorConfig` of the command line: `--preset` (default: the defaults) changed by the
    configuration flags that were given."""
    from app.core.flags import given_changes, replace_nested
    from app.estimation.config import PRESETS, EstimatorConfig

    base = PRESETS[getattr(args, "preset", "default")][0]
    return replace_nested(base, given_changes(args, EstimatorConfig()))


def given_method(args: argparse.Namespace) -> str | None:
    """`--method`, or None where it was not given."""
    return getattr(args, "method", None)


def method_of(args: argparse.Namespace) -> str:
    """`--method`, or the default method where it was not given."""
    from app.estimation.config import DEFAULT_METHOD

    return getattr(args, "method", DEFAULT_METHOD)


def scorer_of(args: argparse.Namespace) -> Path | None:
    """`--scorer`, or None (the shipped weights)."""
    return getattr(args, "scorer", None)


def add_min_confidence(parser: argparse.ArgumentParser) -> None:
    """The estimator's `--min-confidence` (type, help) with its default in the namespace: for a
    command that judges confidences without estimating (`calibrate --check`)."""
    from app.core.flags import flag_fields, with_default
    from app.estimation.config import ConfidenceConfig

    (_, fl, value), = [f for f in flag_fields(ConfidenceConfig()) if f[0] == "min_confidence"]
    parser.add_argument(*fl.names, type=fl.type, metavar=fl.metavar, default=value, help=with_default(fl.help, value))
