"""`bench workers`: the `bop` runner in process (`--workers 1`) against N Ray workers, same images.

All runs happen in this invocation, one after the other, on the same simulated set (rendered
and registered first, untimed; reused when present). Each in-process run goes to a fresh spawned
process with one of `--serial-threads` torch thread counts, so its peak memory is its own. With 2
threads on a loaded machine the in-process run also loses time where its threads wait for each
other (parallel sections end when the slowest, possibly descheduled, thread does); the 1-thread
run shows what the second process alone adds. The Ray run uses
`app.studies.parallel.WorkerPool` (one torch / OpenMP thread per worker), whose start-up
(`ray.init` until every worker has imported the project) is timed on its own. Reported: the
seconds of each run, the speed-up without and with the start-up, each worker's peak resident
memory, how many rows agree (pose and score), and the load average around the runs: the machine
is shared, so a figure taken under load says so.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time
from pathlib import Path

from app.bop import BopDataset, load_results_csv
from app.core.environment import environment
from app.core.errors import AppError
from app.studies.bop_runner import prepare_library, run_bop
from app.studies.parallel import WorkerPool


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=("ycbv-like", "lmo-like"), default="ycbv-like")
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--images-per-scene", type=int, default=5)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--method", default="both+zephyr")
    parser.add_argument("--workers", type=int, default=2, help="Ray workers of the parallel run")
    parser.add_argument("--serial-threads", type=int, nargs="+", default=[2, 1],
                        help="torch threads of the in-process runs, one run each (2: what `make test` and a plain "
                             "run use here; 1: the same work as one worker)")
    parser.add_argument("--dataset", type=Path, default=None,
                        help="dataset folder (default: runs/bench_workers/PRESET_..., rendered when missing)")


def _serial(queue, dataset: str, method: str, out: str, seed: int, threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    t = time.perf_counter()
    run_bop(dataset, method, out, overwrite=True, seed=seed, progress=False)
    queue.put((time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
               torch.get_num_threads()))


def _rows(csv: Path) -> dict:
    import numpy as np

    return {(r.scene_id, r.im_id, r.obj_id): (round(r.score, 6), np.round(r.T_cam_obj, 7).tolist())
            for r in load_results_csv(csv)}


def run(args: argparse.Namespace) -> dict:
    import multiprocessing

    if args.workers < 2:
        raise AppError("--workers must be at least 2 (1 is the in-process run it is compared with)")
    ds_dir = args.dataset or Path("runs/bench_workers") / (
        f"{args.preset}_{args.scenes}x{args.images_per_scene}_{args.width}x{args.height}_s{args.seed}")
    if not (ds_dir / "models" / "models_info.json").is_file():
        from app.sim.synth import synthesize

        synthesize(args.preset, ds_dir, scenes=args.scenes, images_per_scene=args.images_per_scene,
                   width=args.width, height=args.height, seed=args.seed, progress=False)
    ds = BopDataset(ds_dir)
    targets = ds.targets("test")
    n_images = len({(t.scene_id, t.im_id) for t in targets})
    prepare_library(ds, sorted({t.obj_id for t in targets}), ds_dir / "library", seed=args.seed, progress=False)
    out = ds_dir / "bench_workers"
    out.mkdir(exist_ok=True)
    ctx = multiprocessing.get_context("spawn")
    threads = list(dict.fromkeys(args.serial_threads))
    serial_s: dict[int, list] = {t: [] for t in threads}
    serial_rss: dict[int, float] = dict.fromkeys(threads, 0.0)
    parallel_s, startup_s, worker_rss, driver_rss, loads = [], [], [], [], []
    for _ in range(max(1, args.repeats)):
        for t in threads:
            loads.append(os.getloadavg()[0])
            q = ctx.Queue()
            p = ctx.Process(target=_serial, args=(q, str(ds_dir), args.method, str(out / f"serial_t{t}.csv"),
                                                  args.seed, t))
            p.start()
            sec, rss, _threads = q.get()
            p.join()
            serial_s[t].append(sec)
            serial_rss[t] = max(serial_rss[t], rss)
        loads.append(os.getloadavg()[0])
        with WorkerPool(args.workers, progress=False) as pool:
            startup_s.append(pool.startup_s)
            t0 = time.perf_counter()
            run_bop(ds_dir, args.method, out / "parallel.csv", overwrite=True, seed=args.seed, progress=False,
                    pool=pool)
            parallel_s.append(time.perf_counter() - t0)
            worker_rss.append(pool.peak_rss_mb())
        import resource

        driver_rss.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
        loads.append(os.getloadavg()[0])
    med = statistics.median
    rows = {"parallel": _rows(out / "parallel.csv"), **{f"serial_t{t}": _rows(out / f"serial_t{t}.csv") for t in threads}}
    names = list(rows)
    same = {f"{a}_vs_{b}": sum(1 for k, v in rows[a].items() if rows[b].get(k) == v)
            for i, a in enumerate(names) for b in names[i + 1:]}
    par, up = med(parallel_s), med(startup_s)
    return {
        "benchmark": "workers",
        "command": f"python -m app bench workers --preset {args.preset} --scenes {args.scenes} --images-per-scene "
                   f"{args.images_per_scene} --width {args.width} --height {args.height} --method {args.method} "
                   f"--workers {args.workers} --serial-threads {' '.join(map(str, threads))} --repeats {args.repeats}"
                   + (f" --dataset {args.dataset}" if args.dataset else ""),
        "dataset": str(ds_dir), "method": args.method, "images": n_images, "targets": len(targets),
        "repeats": max(1, args.repeats),
        "serial": {f"{t}_threads": {"seconds": med(serial_s[t]), "seconds_per_image": med(serial_s[t]) / max(n_images, 1),
                                    "peak_rss_mb": serial_rss[t], "all_seconds": serial_s[t]} for t in threads},
        "parallel": {"workers": args.workers, "threads_per_worker": 1, "seconds": par,
                     "seconds_per_image": par / max(n_images, 1), "ray_startup_s": up,
                     "worker_peak_rss_mb": worker_rss[-1], "driver_peak_rss_mb": max(driver_rss),
                     "all_seconds": parallel_s, "all_startup_s": startup_s},
        "speedup": {f"vs_{t}_threads": med(serial_s[t]) / par for t in threads},
        "speedup_with_startup": {f"vs_{t}_threads": med(serial_s[t]) / (par + up) for t in threads},
        "rows": {**{n: len(r) for n, r in rows.items()}, "same_pose_and_score": same},
        "load_average_1min": {"before_and_after_each_run": loads, "cores": os.cpu_count()},
        "environment": environment(),
    }
