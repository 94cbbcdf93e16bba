"""Our benchmarks and the report with the paper's tables (`python -m app benchmark`).

1. Generate (or reuse) `lmo-like` and `ycbv-like` with `app.sim.synth` (fixed seeds, test
   objects only).
2. Run every method over every target with the `bop` runner, sharing the hypotheses between
   methods: `app.studies.hypothesis_cache` generates the PPF and SIFT hypotheses of a (frame, object) once
   (cached on disk, so an interrupted benchmark resumes) and replays their measured time, so
   each method's CSV still shows what a cold run of that method costs.
3. Evaluate each CSV with the BOP 2019 protocol (`app.evaluation.ar`).
4. Write REPORT_DIR/report.md + report.json: Table 1 analogue, the hypothesis ablation, the
   stage time breakdown, a time-accuracy plot over PPF settings (paper Figure 4) and pictures
   of hypotheses coloured by score.
"""

from __future__ import annotations

import io as _io
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from app.bop import BopDataset, load_results_csv
from app.core.environment import describe, environment
from app.core.errors import AppError
from app.core.io import atomic_write_bytes, atomic_write_json, atomic_write_text, to_jsonable
from app.estimation.config import EstimatorConfig, PPFConfig
from app.evaluation.ar import eval_dataset, evaluate
from app.library import ObjectLibrary
from app.scoring.weights import DEFAULT_WEIGHTS, load_scorer, weights_digest
from app.studies.bop_runner import library_name, prepare_library, run_bop, stages_path
from app.studies.hypothesis_cache import CachedEstimator
from app.studies.parallel import WorkerLost
from app.studies.run_names import run_name
from app.studies.scanned_library import ScanSettings, build_scanned_library

MODELS = ("true", "scanned", "both")
"""`--models`: rate with the datasets' true meshes, with each object's own simulated scan
(`app.studies.scanned_library`), or both side by side. Every pose is scored against the dataset's
ground truth with its true models."""


@dataclass(frozen=True)
class BenchSpec:
    name: str
    preset: str
    scenes: int
    images_per_scene: int
    seed: int
    min_targets: int
    paper: dict = field(default_factory=dict)
    """Reference AR of the paper on the real dataset (method.md)."""


BENCHMARKS = (
    BenchSpec("lmo-like", "lmo-like", 5, 7, 1001, 200,
              {"ppf": 0.527, "ppf+zephyr": 0.598, "sift+zephyr": 0.011, "both+zephyr": 0.595}),
    BenchSpec("ycbv-like", "ycbv-like", 7, 10, 2002, 300,
              {"ppf": 0.344, "ppf+zephyr": 0.458, "sift+zephyr": 0.390, "both+zephyr": 0.516}),
)
QUICK = {"scenes": 1, "images_per_scene": 2}

TABLE1 = ("ppf", "ppf+zephyr", "sift+zephyr", "both+zephyr", "both+handcrafted", "both+oracle")
ABLATION_EXTRA = ("sift", "ppf+oracle")
"""Methods run only for the hypothesis ablation (generator ranking, per-source oracle)."""
STAGES = ("sift", "ppf", "align", "projection", "scoring", "support_plane", "scoring_exact", "icp", "turns")
PPF_SWEEP = ({"ref_step": 20}, {"ref_step": 10}, {})
"""PPF settings of the time-accuracy plot; {} = the defaults (ref_step 5), whose hypotheses the
main runs already cached."""
PPF_SWEEP_QUICK = ({"ref_step": 20}, {})


REFINE_ABLATION_METHODS = ("both+zephyr", "both+handcrafted")


def _scorer_and_tag(weights, methods) -> tuple[object, str | None]:
    """(the scorer to rate with or None, a short sha1 of its weights file for the CSV names)."""
    if not any(m.endswith("+zephyr") for m in methods):
        return None, None

    path = Path(weights) if weights else DEFAULT_WEIGHTS
    if not path.is_file():
        if weights:
            raise AppError(f"--weights {weights} does not exist")
        return None, None  # no shipped weights: the +zephyr methods report why (n/a)
    return load_scorer(path), weights_digest(path)[:8]


# ------------------------------------------------------------------------- datasets
def make_synth_dataset(spec: BenchSpec, out_dir: Path, scenes: int, images_per_scene: int) -> Path:
    """Render one benchmark with the simulator (`app.sim.synth.synthesize`)."""
    try:
        from app.sim.synth import synthesize
    except ModuleNotFoundError as e:
        raise AppError(f"cannot generate '{spec.name}': the simulator's synth module is not available ({e})") from None
    synthesize(spec.preset, out_dir, scenes=scenes, images_per_scene=images_per_scene, seed=spec.seed)
    return out_dir


def ensure_dataset(spec: BenchSpec, root: Path, quick: bool, regenerate: bool, make_dataset: Callable) -> Path:
    d = root / spec.name
    if d.is_dir() and (d / "models" / "models_info.json").is_file() and not regenerate:
        return d
    n_sc = QUICK["scenes"] if quick else spec.scenes
    n_im = QUICK["images_per_scene"] if quick else spec.images_per_scene
    if d.exists():
        import shutil

        shutil.rmtree(d)
    make_dataset(spec, d, n_sc, n_im)
    return d


# ------------------------------------------------------------------------- one benchmark
def _stage_breakdown(stages_file: Path) -> dict:
    if not stages_file.is_file():
        return {}
    recs = json.loads(stages_file.read_text()).get("images", {}).values()
    recs = list(recs)
    if not recs:
        return {}
    out = {s: float(np.mean([r["stages"].get(s, 0.0) for r in recs])) for s in STAGES}
    out["total"] = float(np.mean([r["time"] for r in recs]))
    out["hypotheses_per_image"] = float(np.mean([r["n_hypotheses"] for r in recs]))
    out["images"] = len(recs)
    return out


def run_method(ds_dir: Path, method: str, out_csv: Path, estimator, library_dir: Path, config=None, limit=None,
               get_object=None, progress: bool = True, scorer=None, pool=None) -> dict:
    """Run + evaluate one method; a missing stage becomes {"error": why} instead of a crash.

    With `limit`, only the first `limit` target images are run and evaluated.
    """
    try:
        run_bop(ds_dir, method, out_csv, library_dir=library_dir, estimator=estimator, config=config,
                limit=limit, get_object=get_object, progress=progress, scorer=scorer, pool=pool)
        return _evaluate_run(_subset_dataset(ds_dir, limit), out_csv, method)
    except WorkerLost:
        raise  # not the method's fault: stop the benchmark, keep what is finished
    except (ImportError, NotImplementedError, AppError) as e:
        # A stage not built yet or missing weights: report it in the table, run the rest.
        return {"method": method, "error": f"{type(e).__name__}: {e}"}


def _subset_dataset(ds_dir: Path, limit: int | None):
    """The evaluation view of the dataset, restricted to the first `limit` target images."""
    base = eval_dataset(ds_dir)
    if limit is None:
        return base

    class _Subset(BopDataset):
        def targets(self, split="test", min_visib_fract=0.1):
            ts = super().targets(split, min_visib_fract)
            keep = set(sorted({(t.scene_id, t.im_id) for t in ts})[:limit])
            return [t for t in ts if (t.scene_id, t.im_id) in keep]

    return _Subset(base.root, models_dir=base.models_dir)


def _pictures(ds_dir: Path, estimator, get_object, out_dir: Path, n: int, scorer=None, config=None) -> list[str]:
    """PNG overlays of the top-10 hypotheses coloured by score (both+ZePHyR) for the first `n`
    targets; the filled outline is the final pose."""
    try:
        from app.viewers.pictures import hypotheses_overlay
    except ModuleNotFoundError:
        return []

    ds = BopDataset(ds_dir)
    method = "both+zephyr"
    if isinstance(estimator, CachedEstimator) and scorer is None:
        from app.scoring.weights import load_scorer

        try:
            scorer = load_scorer()
        except AppError:  # no weights yet: colour by the hand-written score instead
            method = "both+handcrafted"
    written = []
    for t in ds.targets("test")[:n]:
        frame = ds.load_frame("test", t.scene_id, t.im_id)
        obj = get_object(t.obj_id)
        try:
            est = estimator(frame, obj, method, scorer=scorer, config=config)
        except ImportError:
            method = "ppf"
            est = estimator(frame, obj, method, scorer=scorer, config=config)
        if est is None:
            continue
        ok = np.isfinite(est.hypothesis_scores)
        pts = obj.model.points
        if len(pts) == 0 or not ok.any():
            continue
        path = out_dir / f"{ds_dir.name}_s{t.scene_id}_i{t.im_id}_o{t.obj_id}_{method.replace('+', '-')}.png"
        hypotheses_overlay(frame.rgb, frame.K, pts, est.hypotheses.T_cam_obj[ok], est.hypothesis_scores[ok],
                           chosen_T=est.T_cam_obj, top_k=10, out_path=path)
        written.append(path.name)
    return written


def _library_getter(ds_dir: Path, obj_ids: list[int], progress: bool):
    return _loader(prepare_library(BopDataset(ds_dir), obj_ids, ds_dir / "library", progress=progress))


def _scanned_getter(library: Path):
    return _loader(ObjectLibrary(library))


def _loader(lib: ObjectLibrary):
    """obj_id -> the library's object, each loaded once."""
    cache: dict = {}

    def get(obj_id: int):
        if obj_id not in cache:
            cache[obj_id] = lib.load(library_name(obj_id))
        return cache[obj_id]

    return get


def scanned_library_dir(ds_dir: Path, settings: ScanSettings) -> Path:
    """Where a dataset's scanned library lives, beside its true one, keyed by the scan settings."""
    return Path(ds_dir) / f"library-scanned-{settings.key()}"


def _scan_summary(figures: dict) -> dict:
    """Per object: the scan's Chamfer / colour figures and its model, for the report."""
    out = {}
    for o, f in figures.items():
        c = f.get("chamfer_mm") or {}
        out[str(o)] = {"object": f["object"], "scan_to_true_mm": c.get("scan_to_true"),
                       "true_to_scan_mm": c.get("true_to_scan"), "colour_mae_rgb": c.get("colour_mae_rgb"),
                       "frame_check_mm": f.get("frame_check_mm"), "n_points": f.get("n_points"),
                       "diameter_mm": f.get("diameter_mm"), "true_diameter_mm": f.get("true_diameter_mm"),
                       "pass_fitness": [p.get("fitness") for p in f.get("passes", [])[1:]]}
    return out


def run_benchmark(
    out: Path | str,
    quick: bool = False,
    datasets_dir: Path | str | None = None,
    regenerate: bool = False,
    methods: tuple = TABLE1 + ABLATION_EXTRA,
    benchmarks: tuple = BENCHMARKS,
    make_dataset: Callable = make_synth_dataset,
    estimator: Callable | None = None,
    get_object: Callable | None = None,
    sweep: tuple | None = None,
    sweep_images: int | None = None,
    n_pictures: int = 3,
    time_budget_s: float | None = None,
    chunk_images: int = 5,
    progress: bool = True,
    weights: Path | str | None = None,
    pool=None,
    config=None,
    models: str = "true",
    scan_settings: ScanSettings | None = None,
) -> dict:
    """Everything above; returns the report dict (also written as report.json / report.md).

    `models` (`MODELS`): 'scanned' rates every benchmark with each object's own simulated scan
    instead of its true mesh (`build_scanned_library`, `scan_settings`, default the demo's scan;
    the library is kept in DATASET/library-scanned-KEY, KEY a hash of the settings), with its own
    hypothesis cache (OUT/cache/NAME-scanned-KEY) and runs (OUT/runs/NAME-scanned-KEY), so the
    two never mix; the poses are scored against the dataset's ground truth with its true models.
    Its results go to `benchmarks[NAME]["scanned"]`; 'both' runs the two side by side (the
    ablations, sweep and pictures with the true meshes only). An injected `get_object` serves
    both kinds.

    `weights`: the scorer to rate with (default: the shipped one); `config`: the estimator's
    `EstimatorConfig` (default: its defaults). Each run's CSV is named by its method, settings and
    weights (`app.studies.run_names`), so new weights or settings re-rate the cached hypotheses
    instead of reusing another run's CSV.

    Methods advance together, `chunk_images` images at a time, so that with `time_budget_s`
    (shared fairly between the benchmarks) every method has been run on the same first images
    when time is up; the report then says on how many targets it was measured. Everything is
    resumable: a rerun continues where the last one stopped.

    `pool` (an `app.studies.parallel.WorkerPool`): every run's images on its workers, which
    load the objects from each dataset's library themselves (an injected `get_object` is sent
    to them instead); a chunk is then `chunk_images` images per worker, so that all are busy.
    The pictures are drawn in this process.
    """
    out = Path(out)
    if models not in MODELS:
        raise AppError(f"unknown --models {models!r}; choose one of {', '.join(MODELS)}")
    kinds = ("true", "scanned") if models == "both" else (models,)
    scan_settings = scan_settings or ScanSettings()
    if pool is not None:
        chunk_images *= pool.workers
    out.mkdir(parents=True, exist_ok=True)
    given_datasets = datasets_dir
    datasets_dir = Path(datasets_dir) if datasets_dir else out / "datasets"
    sweep = sweep if sweep is not None else (PPF_SWEEP_QUICK if quick else PPF_SWEEP)
    sweep_images = sweep_images if sweep_images is not None else (1 if quick else 2)
    t0 = time.perf_counter()
    deadline = t0 + time_budget_s if time_budget_s else None
    scorer, tag = _scorer_and_tag(weights, methods)
    report: dict = {"quick": quick, "benchmarks": {}, "command": "python -m app benchmark --out " + str(out)
                    + (" --quick" if quick else "") + (f" --weights {weights}" if weights else "")
                    + (f" --datasets {given_datasets}" if given_datasets else "")
                    + (f" --models {models}" if models != "true" else "")
                    + (" --methods " + ",".join(methods) if tuple(methods) != TABLE1 + ABLATION_EXTRA else "")
                    + ("".join(f" --only {b.name}" for b in benchmarks) if tuple(benchmarks) != BENCHMARKS else ""),
                    "weights": {"path": str(weights) if weights else "shipped", "sha1": tag},
                    "environment": environment()}
    config = config or EstimatorConfig()
    refine_k = config.refine.top_k
    paper_k = config.replace(refine__top_k=1)

    def csv(run_dir: Path, m: str, cfg=config, sweep: bool = False) -> Path:
        return run_dir / f"{run_name(m, cfg, tag, sweep)}.csv"
    for i_spec, spec in enumerate(benchmarks):
        ds_dir = ensure_dataset(spec, datasets_dir, quick, regenerate, make_dataset)
        targets = BopDataset(ds_dir).targets("test")
        images = sorted({(t.scene_id, t.im_id) for t in targets})
        obj_ids = sorted({t.obj_id for t in targets})
        variants: dict[str, dict] = {}
        if "true" in kinds:
            run_dir = out / "runs" / spec.name
            est = estimator if estimator is not None else CachedEstimator(out / "cache" / spec.name)
            lib = ds_dir / "library"
            get = get_object or _library_getter(ds_dir, obj_ids, progress)
            run_get = get if pool is None else get_object  # workers load from the library themselves
            variants["true"] = {"run_dir": run_dir, "est": est, "lib": lib, "run_get": run_get}
        if "scanned" in kinds:
            skey = scan_settings.key()
            slib = scanned_library_dir(ds_dir, scan_settings)
            figures = build_scanned_library(ds_dir, slib, scan_settings, obj_ids=obj_ids, progress=progress)
            sget = get_object or _scanned_getter(slib)
            variants["scanned"] = {
                "run_dir": out / "runs" / f"{spec.name}-scanned-{skey}",
                "est": estimator if estimator is not None else CachedEstimator(out / "cache" / f"{spec.name}-scanned-{skey}"),
                "lib": slib, "run_get": sget if pool is None else get_object, "figures": figures}
        bench_deadline = None
        if deadline is not None:
            now = time.perf_counter()
            bench_deadline = now + 0.85 * max(deadline - now, 0.0) / (len(benchmarks) - i_spec)
        all_errors: dict[str, dict[str, str]] = {kind: {} for kind in variants}
        k = 0
        while k < len(images):
            k = min(k + chunk_images, len(images))
            for kind, v in variants.items():
                errors = all_errors[kind]
                for m in methods:
                    if m in errors:
                        continue
                    try:
                        run_bop(ds_dir, m, csv(v["run_dir"], m), library_dir=v["lib"], estimator=v["est"], limit=k,
                                get_object=v["run_get"], progress=progress,
                                scorer=scorer if m.endswith("+zephyr") else None, pool=pool, config=config)
                    except WorkerLost:
                        raise
                    except (ImportError, NotImplementedError, AppError) as e:
                        errors[m] = f"{type(e).__name__}: {e}"  # a stage not built yet or missing weights
            if bench_deadline is not None and time.perf_counter() > bench_deadline:
                break
        limit = None if k >= len(images) else k
        sub = _subset_dataset(ds_dir, limit)
        n_eval = len(sub.targets("test"))
        res: dict = {"dataset": str(ds_dir), "n_targets": n_eval, "n_targets_dataset": len(targets),
                     "n_images": k, "n_images_dataset": len(images), "min_targets": spec.min_targets,
                     "paper": spec.paper, "methods": {}}
        for kind, v in variants.items():
            errors = all_errors[kind]
            into = res["methods"] if kind == "true" else {}
            for m in methods:
                if m in errors:
                    into[m] = {"method": m, "error": errors[m]}
                else:
                    into[m] = _evaluate_run(sub, csv(v["run_dir"], m), m)
            if kind == "scanned":
                res["scanned"] = {"library": str(v["lib"]), "settings": asdict(scan_settings), "settings_key": skey,
                                  "methods": into, "scans": _scan_summary(v["figures"]),
                                  "ratio_to_true": {m: into[m]["AR"] / res["methods"][m]["AR"] for m in methods
                                                    if into[m].get("AR") is not None
                                                    and (res["methods"].get(m) or {}).get("AR")}}
        if "true" not in variants:
            report["benchmarks"][spec.name] = res
            report["seconds"] = time.perf_counter() - t0
            _write_report(out, report)
            continue
        # The paper refines only the top-rated pose; our default refines the best k and rates them
        # again (EstimatorConfig.refine.top_k). Both are reported, on the same hypotheses.
        res["refine_ablation"] = {"default_k": refine_k, "methods": {}}
        if refine_k != 1:
            for m in REFINE_ABLATION_METHODS:
                if m in methods and m not in errors:
                    r = run_method(ds_dir, m, csv(run_dir, m, paper_k), est, lib, config=paper_k, limit=limit,
                                   get_object=run_get, progress=progress, scorer=scorer, pool=pool)
                    res["refine_ablation"]["methods"][m] = {k_: r.get(k_) for k_ in ("AR", "time_per_image", "error")}
        # Time-accuracy over PPF settings (Figure 4), on the first images.
        res["ppf_sweep"] = []
        for st in sweep:
            cfg = config.replace(ppf=PPFConfig(top_k=config.ppf.top_k, **st))
            row = {"settings": st or {"ref_step": "5 (default)"}}
            for m in ("ppf", "ppf+zephyr"):
                r = run_method(ds_dir, m, csv(run_dir / "sweep", m, cfg, sweep=True), est, lib, config=cfg,
                               limit=sweep_images, get_object=run_get, progress=progress,
                               scorer=scorer if m.endswith("+zephyr") else None, pool=pool)
                row[m] = {k_: r.get(k_) for k_ in ("AR", "time_per_image", "error")}
            res["ppf_sweep"].append(row)
        try:
            res["pictures"] = _pictures(ds_dir, est, get, out / "pictures", n_pictures, scorer, config)
        except (ImportError, AppError) as e:
            res["pictures"] = []
            res["pictures_error"] = str(e)
        report["benchmarks"][spec.name] = res
        report["seconds"] = time.perf_counter() - t0
        _write_report(out, report)  # a complete report after each benchmark
    report["seconds"] = time.perf_counter() - t0
    return _write_report(out, report)


def _evaluate_run(ds, csv: Path, method: str) -> dict:
    """AR and stage times of one run's CSV. `n_failed`: targets with no estimate in the CSV,
    counted from the file, so that a run resumed from its cache reports what a fresh one would."""
    rep = evaluate(ds, csv, progress=False)
    have = {(r.scene_id, r.im_id, r.obj_id) for r in load_results_csv(csv)}
    n_failed = len({(t.scene_id, t.im_id, t.obj_id) for t in ds.targets("test")} - have)
    return {
        "method": method,
        "AR": rep["AR"], "AR_VSD": rep["AR_VSD"], "AR_MSSD": rep["AR_MSSD"], "AR_MSPD": rep["AR_MSPD"],
        "time_per_image": rep["time_per_image"], "n_targets": rep["n_targets"], "per_object": rep["per_object"],
        "n_failed": n_failed, "stages": _stage_breakdown(stages_path(csv)), "csv": str(csv),
    }


def _write_report(out: Path, report: dict) -> dict:
    report["plot"] = _plot_sweep(report, out / "ppf_time_accuracy.png")
    report = to_jsonable(report)
    atomic_write_json(out / "report.json", report)
    atomic_write_text(out / "report.md", report_markdown(report))
    return report


# ------------------------------------------------------------------------- report
def _plot_sweep(report: dict, path: Path) -> str | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    drawn = False
    for name, res in report["benchmarks"].items():
        for m, style in (("ppf", "--o"), ("ppf+zephyr", "-s")):
            pts = [(r[m]["time_per_image"], r[m]["AR"]) for r in res.get("ppf_sweep", [])
                   if r.get(m) and r[m].get("AR") is not None and r[m].get("time_per_image", -1) >= 0]
            if pts:
                x, y = zip(*pts, strict=True)
                ax.plot(x, y, style, label=f"{name} {m}")
                drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xscale("log")
    ax.set_xlabel("time per image [s], log scale (2-core CPU, shared)")
    ax.set_ylabel("AR (BOP 2019)")
    ax.set_title("Time vs accuracy over PPF settings (ref_step)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()

    buf = _io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)

    atomic_write_bytes(path, buf.getvalue())
    return path.name


def _fmt(x, nd=3) -> str:
    """A number for the tables; None and the "unknown" time -1 print as a dash."""
    if x is None or (isinstance(x, (int, float)) and x < 0):
        return "—"
    return f"{x:.{nd}f}" if isinstance(x, (int, float)) else str(x)


def _per_object_ar(r: dict | None) -> dict:
    return {str(o): v.get("AR") for o, v in ((r or {}).get("per_object") or {}).items()}


def scanned_markdown(report: dict) -> list[str]:
    """The scanned-model section: AR ratio scanned / true and, per object, its scan and AR."""
    L = ["", "## Scanned models: every object through its own simulated scan", "",
         "Each test object scanned as the demo does (`app.studies.scanned_library`: the simulator's two-sided "
         "scan, reconstructed, placed in the true object's frame with the scan's ground truth, registered with the "
         "dataset's symmetries); the methods rate the same scenes with these models, and the poses are scored "
         "against the ground truth with the true models. Chamfer: mean mm, scan -> true (accuracy) / true -> scan "
         "(completeness, the board contact left out); colour MAE on 0-255 against the albedo.", ""]
    for n, b in report["benchmarks"].items():
        sc = b.get("scanned")
        if not sc:
            continue
        st = sc.get("settings") or {}
        L += [f"**{n}** (scan: {st.get('frames')} frames per pass, {'+'.join(st.get('passes', []))}, "
              f"{st.get('width')}x{st.get('height')}, seed {st.get('seed')}; library `{sc['library']}`)", ""]
        for m, q in (sc.get("ratio_to_true") or {}).items():
            L.append(f"- {m}: AR scanned / true = {_fmt(sc['methods'][m]['AR'])} / {_fmt(b['methods'][m]['AR'])} "
                     f"= **{_fmt(q)}**")
        m = "both+zephyr" if "both+zephyr" in sc["methods"] else next(iter(sc["methods"]), None)
        ar_t, ar_s = _per_object_ar(b["methods"].get(m)), _per_object_ar(sc["methods"].get(m))
        L += ["", f"| obj | object | Chamfer scan->true / true->scan mm | colour MAE | model points | "
              f"{m} AR true | {m} AR scanned |", "|---|---|---|---|---|---|---|"]
        for o, f in (sc.get("scans") or {}).items():
            L.append(f"| {o} | {f['object']} | {_fmt(f.get('scan_to_true_mm'), 2)} / {_fmt(f.get('true_to_scan_mm'), 2)} "
                     f"| {_fmt(f.get('colour_mae_rgb'), 1)} | {f.get('n_points')} | {_fmt(ar_t.get(str(o)))} "
                     f"| {_fmt(ar_s.get(str(o)))} |")
        L.append("")
    return L


def report_markdown(report: dict) -> str:
    names = list(report["benchmarks"])
    L = ["# ZePHyR benchmark report", "",
         f"Regenerate: `{report['command']}` ({report.get('seconds', 0):.0f} s in this invocation, which reuses the "
         "hypotheses and runs it finds under its output folder; a first run takes much longer). "
         "AR is the BOP 2019 average recall (VSD, MSSD, MSPD) from `app.evaluation.ar`. Times are seconds per "
         "image on the shared 2-core CPU: an image's wall time plus the generators' seconds replayed from the "
         "cache (the methods share hypotheses; made with the objects on two threads, a replayed set counts the "
         "seconds its thread took, so these overstate a cold run). A cold run's wall time, every object of an "
         "image in one call: `python -m app bench estimate` (docs/notes/speed.md).", ""]
    if report.get("environment"):
        L += [f"Made with {describe(report['environment'])}.", ""]
    for n in names:
        r = report["benchmarks"][n]
        why = "quick mode" if report["quick"] else "time budget"
        flag = "" if r["n_targets"] >= r["min_targets"] else f" — below the required {r['min_targets']} ({why})"
        L.append(f"- `{n}`: measured on {r['n_targets']} targets in the first {r.get('n_images', '?')} images "
                 f"(dataset: {r.get('n_targets_dataset', r['n_targets'])} targets, {r.get('n_images_dataset', '?')} "
                 f"images){flag}; `{r['dataset']}`")
    L += ["", "## Table 1 analogue (AR)", "",
          "| method | " + " | ".join(f"{n} AR | {n} s/img | paper (real)" for n in names) + " |",
          "|---|" + "---|---|---|" * len(names)]
    scanned = any("scanned" in report["benchmarks"][n] for n in names)
    for m in TABLE1:
        rows = [("true", m)] if not scanned or any(m in report["benchmarks"][n]["methods"] for n in names) else []
        if any(m in (report["benchmarks"][n].get("scanned") or {}).get("methods", {}) for n in names):
            rows.append(("scanned", f"{m} (scanned)"))
        for kind, label in rows:
            cells = []
            for n in names:
                b = report["benchmarks"][n]
                ms = b["methods"] if kind == "true" else (b.get("scanned") or {}).get("methods", {})
                r = ms.get(m, {})
                paper = _fmt(b["paper"].get(m)) if kind == "true" else "—"
                if "error" in r:
                    cells += ["n/a", "n/a", paper]
                else:
                    cells += [_fmt(r.get("AR")), _fmt(r.get("time_per_image"), 2), paper]
            L.append(f"| {label} | " + " | ".join(cells) + " |")
    errs: dict[str, list[str]] = {}
    for n in names:
        for m, r in report["benchmarks"][n]["methods"].items():
            if "error" in r:
                errs.setdefault(r["error"], []).append(f"{n} {m}")
        for m, r in (report["benchmarks"][n].get("scanned") or {}).get("methods", {}).items():
            if "error" in r:
                errs.setdefault(r["error"], []).append(f"{n} {m} (scanned)")
    if errs:
        L += [""] + [f"Not run ({', '.join(who)}): {e}" for e, who in errs.items()]
    L += ["", "### AR components", "", "| benchmark | method | AR_VSD | AR_MSSD | AR_MSPD | failed targets |",
          "|---|---|---|---|---|---|"]
    for n in names:
        for m, r in report["benchmarks"][n]["methods"].items():
            if "error" not in r:
                L.append(f"| {n} | {m} | {_fmt(r['AR_VSD'])} | {_fmt(r['AR_MSSD'])} | {_fmt(r['AR_MSPD'])} | {r['n_failed']} |")
        for m, r in (report["benchmarks"][n].get("scanned") or {}).get("methods", {}).items():
            if "error" not in r:
                L.append(f"| {n} | {m} (scanned) | {_fmt(r['AR_VSD'])} | {_fmt(r['AR_MSSD'])} | {_fmt(r['AR_MSPD'])} "
                         f"| {r['n_failed']} |")
    if scanned:
        L += scanned_markdown(report)
    L += ["", "## Hypothesis ablation (AR by hypothesis source and rating)", "",
          "Generator = the source's own ranking; oracle = the hypothesis closest to GT (upper bound of any rater).", ""]
    for n in names:
        ms = report["benchmarks"][n]["methods"]
        if not ms:  # scanned models only
            continue

        def ar(m, ms=ms):
            r = ms.get(m)
            return "—" if r is None or "error" in r else _fmt(r["AR"])

        L += [f"**{n}**", "", "| source | generator | ZePHyR | handcrafted | oracle |", "|---|---|---|---|---|",
              f"| PPF | {ar('ppf')} | {ar('ppf+zephyr')} | — | {ar('ppf+oracle')} |",
              f"| SIFT | {ar('sift')} | {ar('sift+zephyr')} | — | — |",
              f"| both | — | {ar('both+zephyr')} | {ar('both+handcrafted')} | {ar('both+oracle')} |", ""]
    abl = [(n, report["benchmarks"][n].get("refine_ablation") or {}) for n in names]
    if any(a.get("methods") for _, a in abl):
        L += ["## Refinement: the paper's single ICP vs the best k refined and rated again", "",
              "Same hypotheses and ratings; `k = 1` refines only the top-rated pose (the paper), the default "
              "refines the k best-rated, rates the refined poses again with the same rater and keeps the best, "
              "or, for a rater with a calibrated confidence (zephyr), the one whose turned pose is most likely "
              "right (`EstimatorConfig.refine.top_k`, `refine.by_confidence`).",
              "",
              "| benchmark | method | AR, k = 1 (paper) | s/img | AR, default k | s/img |", "|---|---|---|---|---|---|"]
        for n, a in abl:
            for m, r in (a.get("methods") or {}).items():
                d = report["benchmarks"][n]["methods"].get(m, {})
                L.append(f"| {n} | {m} | {_fmt(r.get('AR'))} | {_fmt(r.get('time_per_image'), 2)} | "
                         f"{_fmt(d.get('AR'))} (k = {a.get('default_k')}) | {_fmt(d.get('time_per_image'), 2)} |")
        L.append("")
    L += ["## Stage time breakdown (mean thread seconds per image)", "",
          "| benchmark | method | " + " | ".join(STAGES) + " | total | hypotheses/img |",
          "|---|---|" + "---|" * (len(STAGES) + 2)]
    for n in names:
        for m in ("both+zephyr", "both+handcrafted"):  # the first that ran
            st = report["benchmarks"][n]["methods"].get(m, {}).get("stages") or {}
            if st:
                L.append(f"| {n} | {m} | " + " | ".join(_fmt(st.get(s), 3) for s in STAGES)
                         + f" | {_fmt(st.get('total'), 3)} | {_fmt(st.get('hypotheses_per_image'), 0)} |")
                break
    L += ["", "Stages (`EstimatorConfig` fields in brackets): `ppf`/`sift` hypothesis generation, `align` the "
          "projective alignment of every hypothesis (`rating.align_iterations`), `projection` point differences "
          "(ZePHyR), `scoring` the rating (network or hand-written score), `support_plane` the rule that drops poses "
          "sunk into the table (`rating.support_plane_threshold`), `scoring_exact` the exact network on the best "
          "`rating.exact_top_n` (ZePHyR), `icp` refinement, `turns` the choice among the refined pose's shape turns "
          "by colour (`refine.turn_by_colour`). Each is summed over the image's objects, which run on two threads "
          "(`--object-threads`), so these are thread seconds: total (the objects' own totals, observation included) "
          "exceeds the image's wall time."]
    L += ["", "Paper (GPU): YCB-V 0.619 s (SIFT 0.142, PPF 0.291, projection 0.051, scoring 0.135); "
          "LM-O 2.949 s (PPF 2.900, projection 0.014, scoring 0.034).", "",
          "## Time vs accuracy over PPF settings", ""]
    for n in names:
        rows = report["benchmarks"][n].get("ppf_sweep", [])
        if rows:
            L += [f"**{n}** (first images only)", "", "| settings | PPF AR | PPF s/img | PPF+ZePHyR AR | PPF+ZePHyR s/img |",
                  "|---|---|---|---|---|"]
            for r in rows:
                a, b = r.get("ppf", {}), r.get("ppf+zephyr", {})
                L.append(f"| {r['settings']} | {_fmt(a.get('AR'))} | {_fmt(a.get('time_per_image'), 2)} | "
                         f"{_fmt(b.get('AR'))} | {_fmt(b.get('time_per_image'), 2)} |")
            L.append("")
    if report.get("plot"):
        L += [f"![time vs accuracy]({report['plot']})", ""]
    pics = [(n, p) for n in names for p in report["benchmarks"][n].get("pictures", [])]
    if pics:
        L += ["## Hypotheses coloured by score (top 10, red = best; filled: the final pose; the file name says "
              "which rating)", ""]
        L += [f"![{p}](pictures/{p})" for _, p in pics]
        L.append("")
    return "\n".join(L)
