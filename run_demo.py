#!/usr/bin/env python
"""Scan-to-grasp demo: scan a novel object, register it, find it in clutter, grasp it.

Default run (nothing external needed): the PyBullet duck, which the scorer never saw in
training, is scanned on the ChArUco board in simulation, fused into a textured mesh,
registered (no training), found in several cluttered scenes by both+ZePHyR, and grasped by a
simulated Franka Panda from the estimated pose. Everything lands in one run folder:
`summary.json`, `summary.md`, `scan/` (mesh + report), `library/`, `pictures/`, `run.rrd`,
`frames/` (for `python -m app view RUN_DIR`).

The simulated scan has two passes, the duck standing and then turned over, aligned and fused
into one closed model (`--single-pass`: standing only, the underside missing).

Your own data: `--scan-dir DIR [DIR2 ...] --board board.json` (real scan frames, one folder per
pass), `--mesh FILE` (skip
scanning), `--scene-dir DIR` (your cluttered frames, one BOP scene folder). The estimator's flags
(`--method`, `--preset`, `--align`, ...) are those of `python -m app estimate`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    from app.commands.estimator_flags import add_estimator_flags
    from app.core.flags import OneLineParser

    p = OneLineParser(prog="run_demo.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/demo-YYYYmmdd-HHMMSS)")
    p.add_argument("--quick", action="store_true", help="a one-minute version: fewer scan frames and scenes")
    p.add_argument("--view", action="store_true", help="serve the viser page when done (127.0.0.1)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--object", default="duck", help="simulated object to scan (a test object of the catalogue)")
    p.add_argument("--name", default=None, help="name in the object library (default: --object or the mesh name)")
    p.add_argument("--scan-dir", type=Path, nargs="+", default=None,
                   help="your scan folder(s) (BOP scene folders with the board): one per pass, the object "
                   "turned over between passes; all are fused in the first one's frame")
    p.add_argument("--single-pass", action="store_true", help="simulated scan: the object standing only")
    p.add_argument("--board", type=Path, default=None, help="board definition JSON (with --scan-dir)")
    p.add_argument("--mesh", type=Path, default=None, help="use this mesh instead of scanning")
    p.add_argument("--scene-dir", type=Path, default=None, help="your cluttered frames (one BOP scene folder)")
    p.add_argument("--scenes", type=int, default=None, help="number of simulated cluttered scenes")
    p.add_argument("--frames", type=int, default=None, help="simulated scan frames per pass")
    p.add_argument("--min-fit", type=float, default=0.3, help="with --scene-dir: the least share of visible surface "
                   "on the observed depth for a pose to count as found")
    p.add_argument("--force", action="store_true", help="replace an existing --out folder")
    add_estimator_flags(p)
    return p


def parse_args(argv=None) -> argparse.Namespace:
    """The command line; `args.method` and `args.estimator` (its `EstimatorConfig`) resolved."""
    from app.commands.estimator_flags import estimator_config, method_of

    args = build_parser().parse_args(argv)
    args.method, args.estimator = method_of(args), estimator_config(args)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from app.core.errors import AppError

    try:
        run_dir = run(args)
    except AppError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the run folder was not completed and has been removed", file=sys.stderr)
        return 130
    if args.view:
        from app.viewers.viser_page import serve

        serve(run_dir, port=args.port, host="127.0.0.1", block=True)
    return 0


def run(args) -> Path:
    from app.core.errors import AppError
    from app.core.io import atomic_dir
    from app.demo import stages
    from app.demo.report import write_outputs

    for d in args.scan_dir or []:
        if not d.is_dir():
            raise AppError(f"scan folder {d} does not exist")
    if args.mesh is not None:
        stages.check_mesh_file(args.mesh)
    if args.scene_dir is not None and not args.scene_dir.is_dir():
        raise AppError(f"scene folder {args.scene_dir} does not exist")
    quick = args.quick
    n_scenes = args.scenes if args.scenes is not None else (2 if quick else 8)
    n_passes = 1 if args.single_pass else 2
    from reconstruction.sim_scan import FRAMES_PER_PASS, FRAMES_SINGLE_PASS, PASSES

    n_frames = args.frames if args.frames is not None else ((16 if quick else FRAMES_SINGLE_PASS) if n_passes == 1
                                                            else (12 if quick else FRAMES_PER_PASS))
    out = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    name = args.name or (args.mesh.stem if args.mesh is not None and args.scan_dir is None else args.object)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()

    # Everything is written into a temporary sibling and renamed at the end: an interrupted
    # run leaves nothing that looks complete.
    with atomic_dir(out, overwrite=args.force) as tmp:
        print(f"[1/4] scan ({'your mesh' if args.mesh else 'your scan' if args.scan_dir else 'simulated, ' + args.object})")
        t = time.perf_counter()
        if args.mesh is not None:
            scan = stages.ScanOutcome(args.mesh.resolve(), {"source": "mesh", "mesh": str(args.mesh)})
        elif args.scan_dir is None:  # the simulated scan: render each pass, then reconstruct
            from reconstruction.sim_scan import scan_simulated_object

            scan = scan_simulated_object(args.object, tmp / "work", tmp / "scan", n_frames, args.estimator.seed,
                                         passes=PASSES[:n_passes], board=args.board)
            timings["scan_render"] = scan.timings_s["render"]
            timings["scan_reconstruct"] = scan.timings_s["reconstruct"]
        else:
            t_rec = time.perf_counter()
            scan = stages.reconstruct_scan(args.scan_dir, args.board, tmp / "scan")
            timings["scan_reconstruct"] = time.perf_counter() - t_rec
        timings["scan"] = time.perf_counter() - t

        print(f"[2/4] register '{name}' (no training)")
        t = time.perf_counter()
        obj, reg = stages.register(scan.mesh_path, name, tmp / "library")
        timings["register"] = time.perf_counter() - t
        print(f"      registered in {reg.timings_s.get('total', timings['register']):.1f} s "
              f"({reg.n_points} points, diameter {reg.diameter * 1000:.0f} mm)")

        from app.commands.estimator_flags import scorer_of
        from app.scoring.weights import load_scorer

        scorer = load_scorer(scorer_of(args)) if "zephyr" in args.method else None
        t = time.perf_counter()
        if args.scene_dir is not None:
            print(f"[3/4] estimate in your frames ({args.scene_dir})")
            scenes = stages.user_scenes(args.scene_dir, obj, scorer, args.method, args.min_fit,
                                        config=args.estimator)
            print("[4/4] grasp: skipped (your frames have no simulated robot cell)")
        else:
            print(f"[3/4] estimate + [4/4] grasp in {n_scenes} cluttered scenes")
            sim_spec = None
            if scan.T_true_scan is not None:  # the simulator drops the real object, not its scan
                from app.sim.catalog import get_object

                sim_spec = get_object(args.object)
            scenes = stages.simulated_scenes(obj, n_scenes, args.estimator.seed, scorer, args.method,
                                             sim_spec=sim_spec, T_sim_obj=scan.T_true_scan, config=args.estimator)
        timings["scenes"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t_all
        summary = write_outputs(tmp, args, obj, scan, reg, scenes, timings)
    final = Path(out)
    from app.demo.report import print_summary

    print_summary(summary, final)
    return final


if __name__ == "__main__":
    sys.exit(main())
