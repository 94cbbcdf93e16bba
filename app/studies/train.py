"""DSAC-style training of the scorer (method.md, "Loss and training").

Loss for one image with hypotheses h_1..h_m, scores s and pose errors e (ADD, or ADD-S for
symmetric objects, metres):  L = sum_i softmax(s)_i * log(e_i + 1e-6), the expected log error of
a hypothesis drawn by the scores. One image is one step (its hypotheses are the batch, so
BatchNorm sees one image's hypotheses, as in the reference).

Adam 3e-4, learning rate x0.1 after 30 % and 80 % of the epochs (the method's 30 and 80 of 100),
the epoch with the lowest validation error on SEEN objects (held-out images) is kept. The
network is trained with the per-view grouping (`view_groupings`, `TrainConfig.grouping`), the
grouping the fast inference path uses. Augmentation per step, all seeded: colour jitter of the
observation (0.2/0.2/0.2/0.05), joint colour jitter of observation and model colours (0.5),
Gaussian depth noise; the observation is rebuilt once per step (one normals + HSV pass).
"""

from __future__ import annotations

import copy
import math
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from app.core.errors import AppError
from app.core.io import atomic_write_json
from app.core.types import ObjectModel, replace
from app.estimation.cascade import exact_cascade
from app.scoring.augmentation import color_jitter
from app.scoring.features import observation_from_arrays, point_differences, rgb_to_hsv
from app.scoring.grouping import Grouping, ViewGroupings, exact_grouping, model_grouping, view_groupings
from app.scoring.network import ZephyrScorer
from app.scoring.samples import Sample
from app.scoring.weights import load_scorer, save_scorer

LOG_EPS = 1e-6


@dataclass
class TrainConfig:
    epochs: int = 30
    seed: int = 0
    lr: float = 3e-4
    milestones: tuple[float, float] = (0.3, 0.8)
    """Fractions of the epochs after which the learning rate drops x0.1."""
    threads: int = 2
    variant: str = "pointnet2"
    drop_channels: tuple[int, ...] = ()
    """Ablations: feature channels set to zero (0-1 coords, 2-4 colour, 5 depth, 6 normals)."""
    concat: bool = False
    """Ablation: feed model and observation values side by side instead of their differences
    (16 channels: u, v, HSV model, HSV observed, z model, depth observed, n' model, n observed)."""
    augment: bool = True
    color_jitter: tuple[float, float, float, float] = (0.2, 0.2, 0.2, 0.05)
    joint_jitter: float = 0.5
    joint_jitter_p: float = 0.5
    depth_noise_m: float = 0.001
    grouping: str = "views"
    """"views": per-hypothesis grouping from the nearest precomputed viewing direction (the
    fast inference default); "model": one model-space grouping shared by all hypotheses;
    "exact": each hypothesis's own FPS + ball query on its (u, v), the paper's network, which
    the estimator uses for its best `exact_top_n` hypotheses; "mixed": each step one or the
    other ("views" or "exact", even odds), for a network that serves both of the estimator's
    stages. With "exact" or "mixed", validation rates like the estimator: fast for all, exact
    for the best `val_exact_top_n`, on one grouping of all points (without the estimator's
    `exact_subsets` averaging, so that runs 12 and 13 of docs/notes/scorer.md compare)."""
    val_exact_top_n: int = 16
    max_hypotheses: int | None = None
    """Use at most this many hypotheses of each sample per step (the GT-like one always)."""
    select_by: str = "error"
    """Epoch selection: "error" (mean top-1 error on validation) or "recall" (top-1 recall at
    0.1 x diameter, ties broken by the error): recall is what the AR thresholds reward; the
    mean error is dominated by a few far-off picks."""
    val_without_gt_like: bool = False
    """Validate without each sample's ground-truth-like hypothesis (index 0), so the scorer is
    judged on the kind of set it meets at test time (the estimator's own hypotheses)."""
    loader_workers: int = 0
    """1: a second thread computes the next steps' features while this one trains (0: inline).
    Features of a 640x480 image (normals, colour jitter) cost about as much as the step."""
    init: str | None = None
    """Weights file to start from (fine-tuning); None: random initialisation."""
    notes: dict = field(default_factory=dict)


def dsac_loss(scores: torch.Tensor, errors: torch.Tensor) -> torch.Tensor:
    """sum_i softmax(scores)_i * log(errors_i + 1e-6) for one image (scores, errors: (M,))."""
    return (torch.softmax(scores, 0) * torch.log(errors + LOG_EPS)).sum()


@dataclass
class PreparedSample:
    sample: Sample
    model: ObjectModel
    """The sample's model restricted to its point subset (the points the features use)."""
    grouping: Grouping
    """Shared model-space grouping (cfg.grouping == "model")."""
    views: ViewGroupings
    """Per-view groupings (cfg.grouping == "views")."""
    errors: torch.Tensor

    def step_grouping(self, cfg: "TrainConfig", hyp_idx: np.ndarray | None) -> Grouping:
        if cfg.grouping == "model":
            return self.grouping
        T = self.sample.T_hyps if hyp_idx is None else self.sample.T_hyps[hyp_idx]
        return self.views.per_hypothesis(T)


def prepare(samples: list[Sample], models: dict[str, ObjectModel]) -> list[PreparedSample]:
    """Samples with their object's point subset and groupings.

    One point subset per object (that of its first sample), so the groupings, the costly part
    (FPS over 42 viewing directions), are computed once per object, as at registration.
    """
    out = []
    sub_cache: dict[str, tuple[ObjectModel, Grouping, ViewGroupings]] = {}
    for s in samples:
        if s.obj not in models:
            raise AppError(f"sample of {s.obj!r} has no object model in its cache; rebuild the cache")
        if s.obj not in sub_cache:
            m = models[s.obj]
            idx = s.point_idx
            sm = replace(m, points=m.points[idx], normals=m.normals[idx], colors=m.colors[idx])
            sub_cache[s.obj] = (sm, model_grouping(sm.points), view_groupings(sm.points))
        sm, g, v = sub_cache[s.obj]
        out.append(PreparedSample(s, sm, g, v, torch.as_tensor(s.errors, dtype=torch.float32)))
    return out


def sample_features(ps: PreparedSample, cfg: TrainConfig, rng: np.random.Generator | None,
                    hyp_idx: np.ndarray | None = None) -> torch.Tensor:
    """(H, P, 7) features of one sample; augmented when `rng` is given."""
    s = ps.sample
    rgb = s.rgb.astype(np.float32) / 255.0
    depth = s.depth
    colors = None
    if rng is not None and cfg.augment:
        rgb = color_jitter(rgb, rng, *cfg.color_jitter)
        if cfg.joint_jitter > 0 and rng.random() < cfg.joint_jitter_p:
            # One jitter over image pixels and model colours together (same parameters).
            j = cfg.joint_jitter
            both = color_jitter(np.concatenate([rgb.reshape(-1, 3), ps.model.colors]), rng, j, j, j, min(0.5, j / 2))
            rgb = both[: rgb.shape[0] * rgb.shape[1]].reshape(rgb.shape)
            colors = both[rgb.shape[0] * rgb.shape[1]:]
        if cfg.depth_noise_m > 0:
            have = depth > 0
            depth = np.where(have, depth + rng.normal(0.0, cfg.depth_noise_m, depth.shape).astype(np.float32), 0.0)
            depth = np.where(depth > 0, depth, 0.0).astype(np.float32)
    obs = observation_from_arrays(rgb, depth, s.K)
    T = s.T_hyps if hyp_idx is None else s.T_hyps[hyp_idx]
    f = point_differences(obs, ps.model, T, model_colors=colors)
    if cfg.concat:
        f = concat_features(obs, ps.model, T, f, colors)
    if cfg.drop_channels:
        f[..., list(cfg.drop_channels)] = 0.0
    return f


CONCAT_CHANNELS = 16


def concat_features(obs, model: ObjectModel, T: np.ndarray, diff: torch.Tensor, colors=None) -> torch.Tensor:
    """The concatenation ablation's input (see TrainConfig.concat): the same integer-pixel
    lookup as the features (clamped to the border), values side by side instead of differenced."""
    Tt = torch.as_tensor(np.asarray(T), dtype=torch.float32)
    p = torch.as_tensor(model.points, dtype=torch.float32)
    nm = torch.as_tensor(model.normals, dtype=torch.float32)
    R, t = Tt[:, :3, :3], Tt[:, :3, 3]
    x = torch.einsum("mij,nj->mni", R, p) + t[:, None]
    n_model = torch.einsum("mij,nj->mni", R, nm)
    K = np.asarray(obs.K)
    z = x[..., 2].clamp_min(1e-6)
    h, w = obs.depth.shape
    u = torch.round(x[..., 0] / z * float(K[0, 0]) + float(K[0, 2])).clamp(0, w - 1).long()
    v = torch.round(x[..., 1] / z * float(K[1, 1]) + float(K[1, 2])).clamp(0, h - 1).long()
    d_obs = obs.depth[v, u]
    n_obs = obs.normals[v, u]
    hsv_obs = obs.hsv[v, u]
    m = Tt.shape[0]
    hsv_m = torch.as_tensor(rgb_to_hsv(model.colors if colors is None else colors))[None].expand(m, -1, -1)
    return torch.cat([diff[..., :2], hsv_m, hsv_obs, x[..., 2:3], d_obs[..., None], n_model, n_obs], -1).contiguous()


def _choose_hyps(n: int, k: int | None, rng: np.random.Generator) -> np.ndarray | None:
    if k is None or k >= n:
        return None
    return np.concatenate([[0], 1 + rng.choice(n - 1, k - 1, replace=False)])


@torch.no_grad()
def evaluate(net: ZephyrScorer, data: list[PreparedSample], cfg: TrainConfig) -> dict:
    """Validation figures: mean top-1 error (m), recall of top-1 at 0.1 x diameter, loss, oracle."""
    if not data:
        return {}
    net.eval()
    top1, rec, losses, oracle = [], [], [], []
    for ps in data:
        keep = np.arange(1 if cfg.val_without_gt_like and len(ps.errors) > 1 else 0, len(ps.errors))
        f = sample_features(ps, cfg, None, keep)
        if net.variant == "pointnet":
            s = net.score(f)
        elif cfg.grouping == "model":
            s = net.score(f, grouping=ps.grouping)
        else:
            s = net.score(f, views=ps.views, poses=ps.sample.T_hyps[keep])
            if cfg.grouping in ("exact", "mixed"):
                s = torch.as_tensor(exact_cascade(net, f, s.numpy().astype(np.float64), cfg.val_exact_top_n))
        e = ps.errors[torch.as_tensor(keep)]
        i = int(torch.argmax(s))
        top1.append(float(e[i]))
        rec.append(float(e[i] < 0.1 * ps.model.diameter))
        losses.append(float(dsac_loss(s, e)))
        oracle.append(float(e.min()))
    return {"val_error_m": float(np.mean(top1)), "val_recall_0.1d": float(np.mean(rec)),
            "val_loss": float(np.mean(losses)), "val_oracle_error_m": float(np.mean(oracle)),
            "val_median_error_m": float(np.median(top1))}


class _Steps:
    """The inputs of each step of one epoch (features, errors, grouping), so that a second
    thread can compute the next steps' features while the network trains on this one. Each
    step's randomness comes from (seed, epoch, step): the same with or without it."""

    def __init__(self, data: list[PreparedSample], cfg: TrainConfig, epoch: int, order: np.ndarray):
        self.data, self.cfg, self.epoch, self.order = data, cfg, epoch, np.asarray(order)

    def __len__(self) -> int:
        return len(self.order)

    def __getitem__(self, k: int):
        cfg = self.cfg
        ps = self.data[int(self.order[k])]
        rng = np.random.default_rng([cfg.seed, self.epoch, int(k)])
        hi = _choose_hyps(len(ps.errors), cfg.max_hypotheses, rng)
        f = sample_features(ps, cfg, rng, hi)
        e = ps.errors if hi is None else ps.errors[torch.as_tensor(hi)]
        if cfg.variant == "pointnet":
            return f, e, None
        exact = cfg.grouping == "exact" or (cfg.grouping == "mixed" and rng.random() < 0.5)
        return f, e, exact_grouping(f) if exact else ps.step_grouping(cfg, hi)


def _prefetched(steps: "_Steps", background: bool, depth: int = 4):
    """The steps in order; with `background`, computed by a second thread up to `depth` ahead.

    A thread, not a DataLoader process: forking a process that already runs OpenMP / Open3D
    threads can deadlock (it did, inside the test suite), and the heavy parts (OpenCV colour
    conversion, numpy and torch kernels) release the GIL."""
    if not background:
        for k in range(len(steps)):
            yield steps[k]
        return
    import queue

    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def work():
        try:
            for k in range(len(steps)):
                if stop.is_set():
                    return
                q.put(steps[k])
        except BaseException as e:  # handed to the consumer, raised there
            q.put(e)

    t = threading.Thread(target=work, name="scorer-features", daemon=True)
    t.start()
    try:
        for _ in range(len(steps)):
            item = q.get()
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while t.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                t.join(0.05)


def selection_key(rec: dict, cfg: TrainConfig):
    """Smaller is better."""
    err = rec.get("val_error_m", rec["train_loss"])
    if cfg.select_by == "recall" and "val_recall_0.1d" in rec:
        return (-rec["val_recall_0.1d"], err)
    return (err,)


def train(train_data: list[PreparedSample], val_data: list[PreparedSample], cfg: TrainConfig,
          out: Path | None = None, ckpt_dir: Path | None = None, progress: bool = True,
          in_channels: int = 7, meta: dict | None = None) -> tuple[ZephyrScorer, list[dict]]:
    """Train; returns the best-validation network (eval mode) and the per-epoch log."""
    from tqdm import tqdm

    if not train_data:
        raise AppError("no training samples; generate some (--generate N) or pass --data")
    torch.set_num_threads(max(1, cfg.threads))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = ZephyrScorer(in_channels=CONCAT_CHANNELS if cfg.concat else in_channels, variant=cfg.variant)
    if cfg.init is not None:
        start = load_scorer(cfg.init)
        if (start.in_channels, start.variant) != (net.in_channels, net.variant):
            raise AppError(f"--init {cfg.init}: a {start.variant} scorer with {start.in_channels} input channels, "
                           f"not {net.variant} with {net.in_channels}")
        net.load_state_dict(start.state_dict())
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    ms = sorted({max(1, int(round(f * cfg.epochs))) for f in cfg.milestones})
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=ms, gamma=0.1)
    log: list[dict] = []
    best, best_state = (math.inf,), None
    if cfg.init is not None:  # the start is a candidate too: a fine-tune that only loses keeps it
        rec = {"epoch": 0, "train_loss": float("nan"), "lr": 0.0, "epoch_s": 0.0, **evaluate(net, val_data, cfg)}
        best, best_state, rec["best"] = selection_key(rec, cfg), copy.deepcopy(net.state_dict()), True
        log.append(rec)
    bar = tqdm(total=cfg.epochs * len(train_data), desc="training scorer", disable=not progress, unit="img")
    for epoch in range(cfg.epochs):
        net.train()
        t0 = time.perf_counter()
        losses = []
        steps = _Steps(train_data, cfg, epoch, rng.permutation(len(train_data)))
        for f, e, grouping in _prefetched(steps, cfg.loader_workers > 0):
            s = net(f, grouping)
            loss = dsac_loss(s, e)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            bar.update(1)
        lr_used = opt.param_groups[0]["lr"]
        sched.step()
        rec = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)), "lr": lr_used,
               "epoch_s": time.perf_counter() - t0}
        rec.update(evaluate(net, val_data, cfg))
        score = selection_key(rec, cfg)
        rec["best"] = False
        if score < best:
            best, best_state = score, copy.deepcopy(net.state_dict())
            rec["best"] = True
        log.append(rec)
        bar.set_postfix(loss=f"{rec['train_loss']:.3f}", val=f"{rec.get('val_error_m', float('nan')) * 1000:.1f}mm")
        if ckpt_dir is not None:
            Path(ckpt_dir).mkdir(parents=True, exist_ok=True)
            save_scorer(net, Path(ckpt_dir) / "last.pt", {"epoch": epoch + 1, "optimizer_lr": opt.param_groups[0]["lr"]})
            atomic_write_json(Path(ckpt_dir) / "log.json", {"config": asdict(cfg), "epochs": log})
        if out is not None:
            atomic_write_json(Path(str(out) + ".log.json"), {"config": asdict(cfg), "meta": meta or {}, "epochs": log})
    bar.close()
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    if out is not None:
        best_rec = min(log, key=lambda r: selection_key(r, cfg))
        save_scorer(net, Path(out), {**(meta or {}), "config": asdict(cfg), "selected_epoch": best_rec["epoch"],
                                     "selected": best_rec})
    return net, log
