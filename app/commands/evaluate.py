"""`evaluate`: the BOP 2019 AR report (VSD / MSSD / MSPD) of a results CSV against a dataset."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.core.validate import output_file

HELP = "AR report (VSD/MSSD/MSPD) of a results CSV against a BOP dataset"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", type=Path, required=True, help="BOP dataset folder (models/, SPLIT/, ...)")
    parser.add_argument("--results", type=Path, required=True, help="BOP results CSV (scene_id,im_id,obj_id,score,R,t,time)")
    parser.add_argument("--split", default="test", help="dataset split (default: test)")
    parser.add_argument("--json", type=output_file, default=None,
                        help="where to write the JSON report (default: RESULTS with .eval.json); a .md is written beside it")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def print_table(report: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"BOP19 AR  ({report['n_targets']} targets, {report['n_images']} images)")
    for col in ("", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "targets"):
        table.add_column(col, justify="right")
    table.add_row("all", *(f"{report[k]:.3f}" for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")), str(report["n_targets"]),
                  style="bold")
    for o, r in report["per_object"].items():
        table.add_row(f"obj {o}", *(f"{r[k]:.3f}" for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")), str(r["n_targets"]))
    Console().print(table)
    t = report["time_per_image"]
    print(f"time per image: {t:.3f} s" if t >= 0 else "time per image: not given")


def run(args: argparse.Namespace) -> int:
    from app.core.io import atomic_write_json, atomic_write_text, to_jsonable
    from app.evaluation.ar import evaluate, report_markdown

    report = to_jsonable(evaluate(args.dataset, args.results, split=args.split, progress=not args.quiet))
    out = args.json or Path(args.results).with_suffix(".eval.json")
    atomic_write_json(out, report)
    atomic_write_text(out.with_suffix(".md"), report_markdown(report))
    print_table(report)
    print(f"wrote {out} and {out.with_suffix('.md')}")
    return 0
