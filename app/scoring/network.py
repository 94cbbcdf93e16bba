"""The ZePHyR scoring network: PointNet++ (single-scale grouping) over point differences.

Input per hypothesis: the (N, C) point differences of `app.scoring.features.point_differences`,
channels [u_norm, v_norm, H_diff, S_diff, V_diff, D_diff, norm_cos]. The first two channels are
the positions that sampling and grouping work on (normalised image coordinates, as in the
paper); the remaining ones are per-point features. Architecture (method.md, 26,657 parameters):

    SA(128 centroids, r=0.2, 32 samples, MLP [16, 32])
    SA(16 centroids,  r=0.5, 16 samples, MLP [32, 64])
    SA(group all, MLP [64, 128])
    FC 64 (dropout 0.4) -> FC 16 (dropout 0.4) -> FC 1
    BatchNorm + ReLU after every layer but the last.

Two ways to group, same weights:

* exact (`grouping=None`): farthest point sampling and ball query on each hypothesis's own
  normalised (u, v), as in the paper. Costly on a CPU (FPS and the N x 128 distance matrix per
  hypothesis dominate), so it is the reference, not the default.
* fixed per object (`model_grouping(model.points)`): centroids chosen once by FPS in model space
  and neighbourhoods found once by a ball query in model space; every hypothesis reuses the same
  indices. The model points under a pose project to (u, v) without changing which ones are
  close on the surface, so the groups are nearly the ones the image would give, and the same
  indices for every hypothesis turn the gathers into one `index_select` over the whole batch.
  The network is trained with this grouping (see docs/notes/scorer.md for the measured cost).

`ZephyrScorer.score` (eval mode) runs a fused inference path: BatchNorm folded into the linear
layers, the first linear layer of each set abstraction applied per point before the gather
(linear commutes with the gather; the centroid offset is subtracted per group), the bias and ReLU
of the second layer moved after the max over neighbours (both are monotone), duplicate
neighbours dropped and centroids run in groups of equal neighbour count with one run structure
for all viewing directions (`bucketed_grouping`), so that hypotheses of any direction share a
chunk, and work buffers reused across calls, so memory stays flat and no large allocation
page-faults per call. Its loops run as TorchScript, without the GIL, so that several job
threads share the work (`USE_TORCHSCRIPT`).
"""

from __future__ import annotations

import pickle
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from app.core.errors import AppError
from app.scoring.visibility import move_below

N_COORDS = 2
"""Leading feature channels used as positions (normalised u, v)."""

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "scorer" / "zephyr_scorer.pt"

# Set-abstraction configuration of method.md: (centroids, radius, samples, mlp).
SA1 = (128, 0.2, 32, (16, 32))
SA2 = (16, 0.5, 16, (32, 64))
SA3_MLP = (64, 128)
FC = (64, 16)
DROPOUT = 0.4


# --------------------------------------------------------------------------- sampling, grouping
def farthest_point_sample(xyz: torch.Tensor, n: int) -> torch.Tensor:
    """(B, N, D) -> (B, n) indices of farthest point sampling, vectorised over the batch.

    Starts from the point farthest from the set's mean, so the result does not depend on the
    order of the points (up to exact ties). With n >= N every point is returned once, then the
    first ones repeat.
    """
    B, N, _ = xyz.shape
    idx = torch.empty(B, n, dtype=torch.long, device=xyz.device)
    d_mean = ((xyz - xyz.mean(1, keepdim=True)) ** 2).sum(-1)
    far = d_mean.argmax(1)
    dist = torch.full((B, N), float("inf"), device=xyz.device, dtype=xyz.dtype)
    ar = torch.arange(B, device=xyz.device)
    for i in range(min(n, N)):
        idx[:, i] = far
        d = ((xyz - xyz[ar, far][:, None, :]) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        far = dist.argmax(1)
    if n > N:
        idx[:, N:] = idx[:, : n - N] if n - N <= N else idx[:, :1]
    return idx


def ball_query(xyz: torch.Tensor, centers: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Up to k nearest points of `xyz` (B, N, D) within `radius` of each of `centers` (B, S, D).

    Returns (B, S, k) indices; slots without a point inside the radius are padded with the
    nearest point (the centroid itself when it belongs to the set).
    """
    k = min(k, xyz.shape[1])
    d = torch.cdist(centers, xyz)
    dk, ik = torch.topk(d, k, dim=-1, largest=False, sorted=True)
    return torch.where(dk > radius, ik[..., :1], ik)


def index_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather rows of x (B, N, C) by idx (B or 1, *S) -> (B, *S, C)."""
    B = x.shape[0]
    if idx.shape[0] == 1:
        return x.index_select(1, idx.reshape(-1)).view(B, *idx.shape[1:], x.shape[-1])
    flat = idx.reshape(B, -1)
    out = torch.gather(x, 1, flat[..., None].expand(-1, -1, x.shape[-1]))
    return out.view(B, *idx.shape[1:], x.shape[-1])


@dataclass(frozen=True)
class Grouping:
    """Sampling and grouping indices of both set abstractions.

    Leading dimension B (one set per hypothesis) or 1 (shared by every hypothesis).
    """

    c1: torch.Tensor
    """(B|1, S1) centroid indices into the N points."""
    n1: torch.Tensor
    """(B|1, S1, K1) neighbour indices into the N points."""
    c2: torch.Tensor
    """(B|1, S2) centroid indices into the S1 first-level centroids."""
    n2: torch.Tensor
    """(B|1, S2, K2) neighbour indices into the S1 first-level centroids."""
    buckets: tuple = ()
    """Inference only (`bucketed_grouping`): SA1's centroids in runs of equal padded neighbour
    count, as (first centroid, last + 1, neighbours per centroid), the same for all B; `n1`
    then holds the runs' neighbour lists one after another, flat, (B, sum of (last - first) x
    count)."""
    buckets2: tuple = ()
    """The same for SA2 (`bucketed_grouping`): its centroids in runs of equal padded count, `n2`
    flat, (B, sum of (last - first) x count)."""

    @property
    def shared(self) -> bool:
        return self.c1.shape[0] == 1

    def to(self, device) -> "Grouping":
        return Grouping(*(t.to(device) for t in (self.c1, self.n1, self.c2, self.n2)), buckets=self.buckets,
                        buckets2=self.buckets2)


def _compact_rows(n: torch.Tensor) -> torch.Tensor:
    """Neighbour lists (..., K) with duplicates dropped, padded with duplicates, cut to the
    longest unique count. Exact for max pooling at inference (max is idempotent): the ball
    query pads with the nearest point, so most of the K slots repeat it (measured: ~6 distinct
    of 32 at r = 0.2 with 600 points)."""
    v, _ = torch.sort(n, dim=-1)
    dup = torch.zeros_like(v, dtype=torch.bool)
    dup[..., 1:] = v[..., 1:] == v[..., :-1]
    order = torch.argsort(dup.to(torch.int8), dim=-1, stable=True)
    v = torch.gather(v, -1, order)
    k = int((~dup).sum(-1).max())
    return v[..., :k].contiguous()


def compact_grouping(g: Grouping) -> Grouping:
    """The same grouping with duplicate neighbours removed (inference only; see _compact_rows)."""
    return Grouping(g.c1, _compact_rows(g.n1), g.c2, _compact_rows(g.n2))


def _runs(n: torch.Tensor, step: int) -> tuple[torch.Tensor, torch.Tensor, tuple]:
    """Neighbour lists n (V, S, K) -> (order (V, S) of the centroids, flat lists (V, R), runs
    ((first, last + 1, count), ...)): each list's distinct entries first, the centroids of each
    row sorted by their distinct count rounded up to `step`, and the centroid of rank r padded
    to the largest such count at rank r over the V rows (padding repeats members of the group)."""
    V, S, K = n.shape
    v, _ = torch.sort(n, dim=-1)
    dup = torch.zeros_like(v, dtype=torch.bool)
    dup[..., 1:] = v[..., 1:] == v[..., :-1]
    nb = torch.gather(v, -1, torch.argsort(dup.to(torch.int8), dim=-1, stable=True))  # distinct first
    distinct = (~dup).sum(-1)
    padded = ((distinct + step - 1) // step * step).clamp_max(int(distinct.max()))
    order = torch.argsort(padded, dim=1, stable=True)
    common = torch.gather(padded, 1, order).amax(0)  # (S,) non-decreasing
    nb = torch.gather(nb, 1, order[..., None].expand(-1, -1, K))
    runs, flat, start = [], [], 0
    for k, c in zip(*torch.unique_consecutive(common, return_counts=True), strict=True):
        k, c = int(k), int(c)
        flat.append(nb[:, start : start + c, :k].reshape(V, -1))
        runs.append((start, start + c, k))
        start += c
    return order, torch.cat(flat, 1).contiguous(), tuple(runs)


def bucketed_grouping(g: Grouping, step: int = 4, step2: int = 2) -> Grouping:
    """The fast path's form of V groupings (leading dimension V: one, or one per viewing
    direction), with the padding cut down and one run structure common to all V.

    `_compact_rows` pads every centroid to the largest distinct-neighbour count of the object
    (measured: 2,860 rows per hypothesis for 1,280 distinct ones, 1,000 points). Here each
    grouping's centroids are reordered by their own distinct count rounded up to a multiple of
    `step`, and the centroid of rank r in every grouping gets the largest of those counts at rank
    r (`_runs`). Runs of equal count then have the same shape in all V groupings, so hypotheses
    of different viewing directions share one chunk of work (measured at 1,000 points, 42 views:
    2,064 rows per hypothesis at step 4, against 1,777 for each view's own runs at step 8 and
    2,861 for one common padding). SA2 is done the same way (`step2`); its centroids may be
    reordered freely because SA3 pools over all of them. The scores are the same: the extra
    slots repeat a neighbour of the same group (max is idempotent), and SA2's indices follow
    SA1's new centroid order.
    """
    V = g.n1.shape[0]
    order, n1, runs = _runs(g.n1, step)
    inverse = torch.argsort(order, dim=1)
    n2 = torch.gather(inverse, 1, g.n2.reshape(V, -1)).view(g.n2.shape)
    order2, n2, runs2 = _runs(n2, step2)
    c2 = torch.gather(torch.gather(inverse, 1, g.c2), 1, order2)
    i32 = torch.int32  # index_select takes int32 indices as fast, and they are half the bytes
    return Grouping(torch.gather(g.c1, 1, order).to(i32), n1.to(i32), c2.to(i32), n2.to(i32), buckets=runs,
                    buckets2=runs2)


def _grouping_from_positions(pos: torch.Tensor, r1: float, r2: float) -> Grouping:
    S1, _, K1, _ = SA1
    S2, _, K2, _ = SA2
    c1 = farthest_point_sample(pos, S1)
    p1 = index_points(pos, c1)
    n1 = ball_query(pos, p1, r1, K1)
    c2 = farthest_point_sample(p1, min(S2, p1.shape[1]))
    p2 = index_points(p1, c2)
    n2 = ball_query(p1, p2, r2, K2)
    return Grouping(c1, n1, c2, n2)


def exact_grouping(features: torch.Tensor) -> Grouping:
    """Per-hypothesis FPS and ball query on the normalised (u, v) (the paper's network)."""
    with torch.no_grad():
        return _grouping_from_positions(features[..., :N_COORDS].contiguous(), SA1[1], SA2[1])


def model_grouping(points: np.ndarray | torch.Tensor, radius_scale: float = 1.0) -> Grouping:
    """One grouping per object from its model points (N, 3), shared by every hypothesis.

    The points are centred and divided by sqrt(trace(cov) / 3), the spread one image axis sees on
    average over viewpoints, so the radii 0.2 and 0.5 mean what they mean on normalised (u, v).
    """
    p = torch.as_tensor(np.asarray(points, dtype=np.float32))
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError(f"model points must have shape (N, 3), got {tuple(p.shape)}")
    p = p - p.mean(0)
    scale = float(torch.sqrt((p**2).sum(1).mean() / 3.0).clamp_min(1e-9))
    p = (p / scale)[None]
    with torch.no_grad(), _single_threaded_ops():
        return _grouping_from_positions(p, SA1[1] * radius_scale, SA2[1] * radius_scale)


@dataclass(frozen=True)
class ViewGroupings:
    """Groupings of one object precomputed for V viewing directions x A in-plane angles
    (registration-time work).

    For each (direction, angle) the model points are projected orthographically onto the image
    plane of a camera looking along the direction with its x axis at that angle, normalised per
    image axis like the features' (u, v) (per-axis normalisation is why the in-plane angle
    matters), and sampled and grouped exactly as the paper's network does on (u, v). A
    hypothesis uses the grouping of the bin nearest to its own camera orientation: image-plane
    neighbourhoods (front and back surfaces that overlap in the image share a group, as in the
    exact network) at the cost of one shared `index_select` per bin.
    """

    directions: torch.Tensor
    """(V, 3) unit viewing directions (camera optical axis) in the object frame."""
    basis: torch.Tensor
    """(V, 2, 3) reference in-plane axes (a0, b0) of each direction."""
    n_angles: int
    """In-plane angle bins over [0, pi) (a 180 degree turn leaves the grouping unchanged)."""
    grouping: Grouping
    """Indices with leading dimension V * n_angles (bin = view * n_angles + angle)."""

    def assign(self, T_cam_obj: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(M,) bin of each pose (M, 4, 4): nearest direction, then nearest in-plane angle."""
        T = torch.as_tensor(np.asarray(T_cam_obj), dtype=torch.float32)
        axis = T[:, 2, :3]  # R^T e_z: the optical axis in the object frame
        view = (axis @ self.directions.T).argmax(1)
        if self.n_angles == 1:
            return view
        ex = T[:, 0, :3]  # the camera's x axis in the object frame
        bas = self.basis[view]
        theta = torch.atan2((ex * bas[:, 1]).sum(1), (ex * bas[:, 0]).sum(1)) % np.pi
        ang = torch.round(theta / (np.pi / self.n_angles)).long() % self.n_angles
        return view * self.n_angles + ang

    def select(self, view: int) -> Grouping:
        """The grouping of one bin."""
        g = self.grouping
        return Grouping(*(t[view : view + 1] for t in (g.c1, g.n1, g.c2, g.n2)))

    def fast(self) -> Grouping:
        """All bins in the fast path's form (`bucketed_grouping`), cached."""
        cache = self.__dict__.setdefault("_fast", {})
        if "g" not in cache:
            cache["g"] = bucketed_grouping(self.grouping)
        return cache["g"]

    def per_hypothesis(self, T_cam_obj) -> Grouping:
        """A (M, ...) grouping, one row per hypothesis (for training)."""
        v = self.assign(T_cam_obj)
        g = self.grouping
        return Grouping(g.c1[v], g.n1[v], g.c2[v], g.n2[v])


def fibonacci_directions(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def view_groupings(points: np.ndarray | torch.Tensor, n_views: int = 42, n_angles: int = 1) -> ViewGroupings:
    """Precompute groupings of the model points for `n_views` directions x `n_angles` in-plane
    angles (see ViewGroupings). The shipped weights were trained with n_angles = 1."""
    p = torch.as_tensor(np.asarray(points, dtype=np.float32))
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError(f"model points must have shape (N, 3), got {tuple(p.shape)}")
    d = torch.as_tensor(fibonacci_directions(n_views), dtype=torch.float32)
    helper = torch.where(d[:, :1].abs() < 0.9, torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([[0.0, 1.0, 0.0]]))
    a0 = torch.nn.functional.normalize(torch.cross(d, helper, dim=1), dim=1)
    b0 = torch.cross(d, a0, dim=1)
    th = torch.arange(n_angles, dtype=torch.float32) * (np.pi / n_angles)
    a = torch.cos(th)[None, :, None] * a0[:, None] + torch.sin(th)[None, :, None] * b0[:, None]  # (V, A, 3)
    b = torch.cross(d[:, None].expand_as(a), a, dim=2)
    a, b = a.reshape(-1, 3), b.reshape(-1, 3)
    uv = torch.stack([p @ a.T, p @ b.T], -1).transpose(0, 1).contiguous()  # (V*A, N, 2)
    uv = (uv - uv.mean(1, keepdim=True)) / uv.std(1, keepdim=True, correction=0).clamp_min(1e-9)
    with torch.no_grad(), _single_threaded_ops():  # 128 tiny sequential steps: barriers cost more
        g = _grouping_from_positions(uv, SA1[1], SA2[1])
    return ViewGroupings(d, torch.stack([a0, b0], 1), n_angles, g)


def reference_grouping(features: torch.Tensor, which: int = 0) -> Grouping:
    """A shared grouping from the (u, v) of one hypothesis, for callers without model points."""
    return exact_grouping(features[which : which + 1])


# --------------------------------------------------------------------------------- the network
def _mlp(channels: list[int]) -> nn.ModuleList:
    layers = nn.ModuleList()
    for cin, cout in zip(channels[:-1], channels[1:], strict=True):
        lin = nn.Linear(cin, cout)
        nn.init.zeros_(lin.bias)  # followed by BatchNorm: a bias is redundant (see _apply_cf)
        layers.append(nn.ModuleDict({"lin": lin, "bn": nn.BatchNorm1d(cout)}))
    return layers


def _apply_cf(layers: nn.ModuleList, x: torch.Tensor) -> torch.Tensor:
    """Linear + BN + ReLU over the channel dimension of x (C, *rest), one matmul per layer."""
    rest = x.shape[1:]
    h = x.reshape(x.shape[0], -1)
    for layer in layers:
        lin = layer["lin"]
        # No bias: it is zero at init and BatchNorm cancels any constant, so it stays zero
        # (its gradient is exactly zero); skipping it saves a full pass over h.
        h = torch.relu(layer["bn"](torch.mm(lin.weight, h)[None])[0])
    return h.view(h.shape[0], *rest)


def _gather_cf(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather x (C, B, N) along the points by idx (B or 1, *S) -> (C, B, prod(S))."""
    if idx.shape[0] == 1:
        return x.index_select(2, idx.reshape(-1))
    flat = idx.reshape(1, idx.shape[0], -1).expand(x.shape[0], -1, -1)
    return torch.gather(x, 2, flat)


def _fold(layer: nn.ModuleDict, use_bias: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """BatchNorm (running statistics) folded into the linear layer: (W (out, in), b (out,)).

    Set-abstraction layers never add their linear bias (see `_apply_cf`), so neither does this
    unless `use_bias` (the head's layers, which run as plain nn.Linear).
    """
    lin, bn = layer["lin"], layer["bn"]
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    b = lin.bias if use_bias else torch.zeros_like(lin.bias)
    return (lin.weight * s[:, None]).detach(), ((b - bn.running_mean) * s + bn.bias).detach()


class ZephyrScorer(nn.Module):
    """Rates pose hypotheses from their point differences; higher score = better pose.

    `variant="pointnet2"` is the paper's network; `variant="pointnet"` is the ablation without
    grouping (shared per-point MLP [32, 64, 128], max pool, the same head).
    """

    def __init__(self, in_channels: int = 7, variant: str = "pointnet2"):
        super().__init__()
        if variant not in ("pointnet2", "pointnet"):
            raise ValueError(f"variant must be 'pointnet2' or 'pointnet', got {variant!r}")
        if in_channels <= N_COORDS:
            raise ValueError(f"in_channels must exceed {N_COORDS} (u, v first), got {in_channels}")
        self.in_channels = in_channels
        self.variant = variant
        nf = in_channels - N_COORDS
        if variant == "pointnet2":
            self.sa1 = _mlp([N_COORDS + nf, *SA1[3]])
            self.sa2 = _mlp([N_COORDS + SA1[3][-1], *SA2[3]])
            self.sa3 = _mlp([N_COORDS + SA2[3][-1], *SA3_MLP])
            head_in = SA3_MLP[-1]
        else:
            self.pn = _mlp([in_channels, 32, 64, 128])
            head_in = 128
        self.fc = _mlp([head_in, *FC])
        self.drop = nn.Dropout(DROPOUT)
        self.out = nn.Linear(FC[-1], 1)
        self.low_precision = False
        """Fast path only: the widest matmul (SA1's second layer) in bfloat16 on CPUs with bf16."""

    # -- training / reference forward ---------------------------------------------------------
    def forward(self, features: torch.Tensor, grouping: Grouping | None = None) -> torch.Tensor:
        """features (B, N, C) -> scores (B,). `grouping=None` groups exactly per hypothesis.

        Runs on (C, B, points) tensors: every shared-MLP layer is one plain (Cout, Cin) @ (Cin, R)
        matmul and BatchNorm reduces along contiguous memory, ~4x faster on a CPU than
        BatchNorm over (rows, C).
        """
        self._check(features)
        k = N_COORDS
        B = features.shape[0]
        xt = features.permute(2, 0, 1).contiguous()  # (C, B, N)
        if self.variant == "pointnet":
            g = _apply_cf(self.pn, xt).amax(2).t()
        else:
            if grouping is None:
                grouping = exact_grouping(features)
            grouping = grouping.to(features.device)
            uv = xt[:k]
            S1, K1 = grouping.n1.shape[1:]
            S2, K2 = grouping.n2.shape[1:]
            # SA1: [uv_j - uv_c, f_j] over the K1 neighbours of each of the S1 centroids.
            p1 = _gather_cf(uv, grouping.c1)  # (2, B, S1)
            g = _gather_cf(xt, grouping.n1).view(-1, B, S1, K1)
            g = torch.cat([g[:k] - p1[..., None], g[k:]], 0).view(-1, B, S1 * K1)
            f1 = _apply_cf(self.sa1, g).view(-1, B, S1, K1).max(3).values  # (32, B, S1)
            # SA2
            x1 = torch.cat([p1, f1], 0)
            p2 = _gather_cf(p1, grouping.c2)  # (2, B, S2)
            g = _gather_cf(x1, grouping.n2).view(-1, B, S2, K2)
            g = torch.cat([g[:k] - p2[..., None], g[k:]], 0).view(-1, B, S2 * K2)
            f2 = _apply_cf(self.sa2, g).view(-1, B, S2, K2).max(3).values  # (64, B, S2)
            # SA3 (group all: absolute positions)
            g = _apply_cf(self.sa3, torch.cat([p2, f2], 0)).amax(2).t()  # (B, 128)
        for layer in self.fc:
            g = self.drop(torch.relu(layer["bn"](layer["lin"](g))))
        return self.out(g)[:, 0]

    def _check(self, features: torch.Tensor) -> None:
        if features.ndim != 3 or features.shape[-1] != self.in_channels:
            raise ValueError(
                f"features must have shape (M, N, {self.in_channels}), got {tuple(features.shape)}"
            )

    # -- fast inference -----------------------------------------------------------------------
    @torch.no_grad()
    def score(
        self,
        features: torch.Tensor | np.ndarray,
        model_points: np.ndarray | None = None,
        grouping: Grouping | None = None,
        exact: bool = False,
        chunk: int = 32,
        poses: np.ndarray | None = None,
        views: "ViewGroupings | None" = None,
    ) -> torch.Tensor:
        """Scores (M,) float32 of M hypotheses, in eval mode, chunked to keep memory flat.

        Grouping (see docs/notes/scorer.md for the measured accuracy of each):
        `grouping` if given; else `exact=True`: per-hypothesis FPS + ball query (the paper's
        network, slow on a CPU); else with `poses` ((M, 4, 4) T_cam_obj of the hypotheses) and
        `views` or `model_points` (the object's ObjectModel.points, in the order
        point_differences used): the precomputed per-view grouping of each hypothesis's
        nearest viewing direction (cached per object; what the network is trained with: pass
        poses); else the grouping of the first hypothesis's own (u, v), shared by all (better
        measured than one model-space grouping, which holds too few distinct neighbours).
        """
        was_training = self.training
        self.eval()
        try:
            x = torch.as_tensor(features, dtype=torch.float32)
            dev = next(self.parameters()).device
            x = x.to(dev)
            self._check(x)
            if x.shape[0] == 0:
                return torch.zeros(0, device=dev)
            if self.variant == "pointnet" or exact:
                return torch.cat([self.forward(x[s : s + 64]) for s in range(0, x.shape[0], 64)])
            if grouping is None and poses is not None and (views is not None or model_points is not None):
                views = views if views is not None else self._cached_grouping(model_points, views=True)
                return self._score_by_view(x, views, poses, chunk)
            if grouping is None:
                grouping = reference_grouping(x)
            if not grouping.shared:
                parts = (grouping.c1, grouping.n1, grouping.c2, grouping.n2)
                return torch.cat([self.forward(x[s : s + 64], Grouping(*(t[s : s + 64] for t in parts)))
                                  for s in range(0, x.shape[0], 64)])
            if int(grouping.n1.max()) >= x.shape[1]:
                raise ValueError("grouping indices exceed the number of points; wrong model_points?")
            return self._fast_many(x, bucketed_grouping(grouping).to(dev), None, chunk)
        finally:
            self.train(was_training)

    def _cached_grouping(self, points: np.ndarray, views: bool = False):
        key = (views, points.shape, hash(np.ascontiguousarray(points, dtype=np.float32).tobytes()))
        cache = self.__dict__.setdefault("_grouping_cache", {})
        if key not in cache:
            if len(cache) > 64:
                cache.clear()
            cache[key] = view_groupings(points) if views else model_grouping(points)
        return cache[key]

    def _score_by_view(self, x: torch.Tensor, views: ViewGroupings, poses, chunk: int) -> torch.Tensor:
        """Fast path with each hypothesis on the grouping of its nearest viewing direction."""
        if len(poses) != x.shape[0]:
            raise ValueError(f"{len(poses)} poses for {x.shape[0]} hypotheses")
        return self._fast_many(x, views.fast().to(x.device), views.assign(poses).to(x.device), chunk)

    def _fast_many(self, x: torch.Tensor, grp: Grouping, bins: torch.Tensor | None, chunk: int) -> torch.Tensor:
        """`_fast` on all of x, split into n contiguous parts for n torch threads.

        On a CPU with n > 1 torch threads the parts go to n Python threads, each running its
        ops single-threaded (torch releases the GIL inside ops). The fast path is hundreds of
        small ops; with intra-op parallelism each one ends in a barrier, and on a shared,
        oversubscribed CPU one descheduled thread stalls every barrier (measured: 22 s instead
        of 1.1 s for 1100 hypotheses under a load of 17 on 2 cores). Job-level threads have no
        barriers. torch's thread count is set to 1 for the duration and restored. Work buffers
        are kept between calls (`_work_buffers`), so calls from several Python threads take
        turns (`_WORK_LOCK`).
        """
        x = x.contiguous()
        M = x.shape[0]
        w, lead = self._fast_weights(x), _slot_major(grp)
        n = max(1, min(_workers(x), M))
        q = n * -(-M // (n * _PART))  # equal parts, a multiple of n, of at most _PART hypotheses
        parts = [slice(i * M // q, (i + 1) * M // q) for i in range(q)]
        parts = [p for p in parts if p.stop > p.start]
        with _WORK_LOCK:
            bufs = _work_buffers(n)
            if n <= 1 or len(parts) == 1:
                return torch.cat([self._fast(x[p], grp, None if bins is None else bins[p], chunk=chunk, w=w,
                                             ws=bufs[0], lead=lead) for p in parts] or [x.new_empty(0)])
            from concurrent.futures import ThreadPoolExecutor

            def run(i):  # thread i: parts i, i + n, ... with buffer set i (the parts are equal)
                return [self._fast(x[p], grp, None if bins is None else bins[p], chunk=chunk, w=w, ws=bufs[i],
                                   lead=lead) for p in parts[i::n]]

            with _single_threaded_ops(), ThreadPoolExecutor(n) as ex:
                done = list(ex.map(run, range(n)))
            return torch.cat([done[j % n][j // n] for j in range(len(parts))])

    def _fast_weights(self, x: torch.Tensor) -> dict:
        """BatchNorm-folded, transposed weights of the fast path (once per `score` call)."""
        (W1, b1), (W2, b2) = (_fold(layer) for layer in self.sa1)
        (W3, b3), (W4, b4) = (_fold(layer) for layer in self.sa2)
        (W5, b5), (W6, b6) = (_fold(layer) for layer in self.sa3)
        (W7, b7), (W8, b8) = (_fold(layer, use_bias=True) for layer in self.fc)
        k = N_COORDS
        lp = self.low_precision and x.device.type == "cpu" and _bf16_ok()

        def T(m):
            return m.t().contiguous()

        # the fast path keeps SA1's and SA2's outputs less their biases b2, b4 (see `_fast`);
        # the next layer adds them back: W (f + b) = W f + W b
        b3 = b3 + W3[:, k:] @ b2
        b5 = b5 + W5[:, k:] @ b4
        return dict(lp=lp, dt=torch.bfloat16 if lp else x.dtype, b1=b1, b2=b2, b3=b3, b4=b4, b5=b5, b6=b6,
                    b7=b7, b8=b8, b9=self.out.bias.detach(), W1t=T(W1), W1uv=T(W1[:, :k]),
                    W2l=T(W2).to(torch.bfloat16 if lp else x.dtype), W3uv=T(W3[:, :k]), W3f=T(W3[:, k:]),
                    W4t=T(W4), W5uv=T(W5[:, :k]), W5f=T(W5[:, k:]), W6t=T(W6), W7t=T(W7), W8t=T(W8),
                    W9t=T(self.out.weight.detach()))

    def _fast(self, x: torch.Tensor, grp: Grouping, bins: torch.Tensor | None = None, chunk: int = 32,
              w: dict | None = None, ws: dict | None = None, lead: list | None = None) -> torch.Tensor:
        """Scores of x (M, N, C) on a `bucketed_grouping`; hypothesis i uses grouping bins[i]
        (all the first without `bins`).

        SA1 runs a chunk of hypotheses at a time through work buffers that stay in cache
        (`_fast_sa1`); SA2, SA3 and the head run on blocks of `_BLOCK` hypotheses
        (`_fast_sa2_head`). Both loops are TorchScript (see `USE_TORCHSCRIPT`). Every gather
        is one `index_select` over a chunk flattened to rows, so hypotheses of different
        viewing directions share a chunk. ReLU(a - c) is computed as max(a, c) - c: the
        max(a, c) pass replaces a subtraction and a ReLU pass over the widest tensor, and the
        centroid's W c is subtracted once per group after the max over neighbours.
        `w`: `_fast_weights`; `ws`: work buffers kept between calls (one dict per thread);
        `lead`: `_slot_major(grp)`, when the caller already has it (it scores in parts).
        """
        w = w if w is not None else self._fast_weights(x)
        ws = ws if ws is not None else {}
        x = x.contiguous()
        M, N, C = x.shape
        dev = x.device
        bins = torch.zeros(M, dtype=torch.long, device=dev) if bins is None else bins.to(dev, torch.long)
        lp, dt = w["lp"], w["dt"]
        b1, b2, b3, b4, b5, b6, b7, b8, b9 = (w[f"b{i}"] for i in range(1, 10))
        W1t, W1uv, W2l, W3uv, W3f, W4t = (w[n] for n in ("W1t", "W1uv", "W2l", "W3uv", "W3f", "W4t"))
        W5uv, W5f, W6t, W7t, W8t, W9t = (w[n] for n in ("W5uv", "W5f", "W6t", "W7t", "W8t", "W9t"))
        c1_, c2_, c3_, c4_ = W1t.shape[1], W2l.shape[1], W3f.shape[1], W4t.shape[1]
        k = N_COORDS
        S1, R1 = grp.c1.shape[1], grp.n1.shape[1]
        S2, R2 = grp.c2.shape[1], grp.n2.shape[1]
        runs, runs2 = _run_rows(grp.buckets, grp.n1), _run_rows(grp.buckets2, grp.n2)
        out = torch.empty(M, device=dev)
        if M == 0:
            return out
        xf = x.view(M * N, C)
        B = max(1, min(chunk, M))
        P = max(1, min(_BLOCK, M))
        L = max(e - a for a, e, _, _ in runs) * max(kk for _, _, kk, _ in runs)
        buf = {name: _buffer(ws, name, shape, like, dtype) for name, shape, like, dtype in (
            ("p1", (M, S1, k), x, None), ("f1", (M, S1, c2_), x, None),
            ("ic", (B, S1), grp.c1, None), ("idx", (B * R1,), grp.n1, None), ("pc", (B * S1, C), x, None),
            ("cen", (B, S1, c1_), x, None), ("a1", (B * N, c1_), x, None), ("g1", (B * R1, c1_), x, dt),
            ("h1", (B * L * c2_,), x, dt), ("m1", (B, S1, c2_) if lp else (1,), x, dt),
            ("a1l", (B * N, c1_) if lp else (1,), x, dt), ("cenl", (B, S1, c1_) if lp else (1,), x, dt),
            ("i2", (P, R2), grp.n2, None), ("ic2", (P, S2), grp.c2, None), ("a2", (P * S1, c3_), x, None),
            ("g2", (P * R2, c3_), x, None), ("h2", (P * R2, c4_), x, None), ("cen2", (P * S2, c3_), x, None),
            ("f2", (P, S2, c4_), x, None), ("q2", (P * S2, k), x, None),
            ("h5", (P * S2, W5f.shape[1]), x, None), ("h6", (P * S2, W6t.shape[1]), x, None),
            ("h7", (P, W6t.shape[1]), x, None))}
        lead = lead if lead is not None else _slot_major(grp)
        _fast_sa1()(xf, N, B, bins, grp.c1, grp.n1, [list(r) for r in runs], lead, W1t, W1uv, -b1, W2l, W2l.float(),
                    -b2, buf, lp)
        _fast_sa2_head()(buf["f1"].view(M * S1, c2_), buf["p1"].view(M * S1, k), P, bins, grp.c2, grp.n2,
                         [list(r) for r in runs2], W3f, W3uv, -b3, W4t, -b4, W5f, W5uv, b5, W6t, b6, W7t, b7, W8t,
                         b8, W9t, b9, buf, out)
        return out


# The fast path's loops run as TorchScript: a scripted function runs its whole loop without the
# GIL, so the job threads of `_fast_many` do not wait on each other between their hundreds of
# small ops (measured: 40k tiny ops on each of 2 threads, 311 ms from Python, 89 ms scripted,
# 79 ms for one thread alone; the scorer's 1100 hypotheses at 2 threads, docs/notes/scorer.md).
# torch 2.13 marks torch.jit.script deprecated but ships it; where it is missing or cannot
# compile (no source files, e.g. a zipped install), the same functions run as plain Python:
# the same scores, only slower with several threads. Compiled once per process, on first use.
USE_TORCHSCRIPT = True
"""False: run the fast path's loops as plain Python (the fallback; tests compare the two)."""
_SCRIPTED: dict = {}
_SCRIPT_LOCK = threading.Lock()


def _scripted(fn):
    """`fn` compiled by TorchScript on first call of the returned getter (or `fn` itself)."""

    def get():
        if not USE_TORCHSCRIPT:
            return fn
        with _SCRIPT_LOCK:
            if fn.__name__ not in _SCRIPTED:
                try:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", DeprecationWarning)
                        _SCRIPTED[fn.__name__] = torch.jit.script(fn)
                except (OSError, RuntimeError, AttributeError) as e:
                    warnings.warn(f"TorchScript unavailable ({type(e).__name__}); the scorer's fast path runs as "
                                  "plain Python (same scores, slower with several threads)", RuntimeWarning,
                                  stacklevel=2)
                    _SCRIPTED[fn.__name__] = fn
            return _SCRIPTED[fn.__name__]

    get.__wrapped__ = fn
    return get


@_scripted
def _fast_sa1(xf: torch.Tensor, N: int, B: int, bins: torch.Tensor, c1: torch.Tensor, n1: torch.Tensor,
              runs: list[list[int]], lead: list[torch.Tensor], W1t: torch.Tensor, W1uv: torch.Tensor,
              nb1: torch.Tensor, W2l: torch.Tensor, W2f: torch.Tensor, nb2: torch.Tensor,
              buf: dict[str, torch.Tensor], lp: bool) -> None:
    """SA1 of `ZephyrScorer._fast`, B hypotheses at a time, into buf["f1"] and buf["p1"].

    First layer per point, gather, max(., centroid term), second layer, max over each group's
    neighbours; one matmul and one max per run of equal neighbour count, so that the run's
    output stays in cache. `lead`: each run's neighbour lists slot-major, (kk, views,
    centroids). The first layer's bias b1 is folded into the centroid term:
    ReLU(a + b1 - c) = max(a, c - b1) - (c - b1). The output is kept less its bias b2:
    ReLU(m - W2 c + b2) - b2 = max(m - W2 c, -b2), one pass; SA2's first layer adds it back
    through its bias (`_fast_weights`).
    """
    M = bins.shape[0]
    C = xf.shape[1]
    S1, R1 = c1.shape[1], n1.shape[1]
    c1_, c2_ = W1t.shape[1], W2l.shape[1]
    W1u, W1v = W1uv[0], W1uv[1]
    p1, f1 = buf["p1"], buf["f1"]
    for s in range(0, M, B):
        b = min(B, M - s)
        bb = bins[s : s + b]
        xc = xf[s * N : (s + b) * N]
        A1 = torch.mm(xc, W1t, out=buf["a1"][: b * N])  # first: the gathers below then read xc from cache
        off = (torch.arange(b, device=xf.device, dtype=n1.dtype) * N)[:, None]
        ic = buf["ic"][:b]
        torch.index_select(c1, 0, bb, out=ic).add_(off)
        pc = torch.index_select(xc, 0, ic.view(-1), out=buf["pc"][: b * S1]).view(b, S1, C)
        cen = buf["cen"][:b]
        torch.addcmul(nb1, pc[:, :, 0:1], W1u, out=cen).addcmul_(pc[:, :, 1:2], W1v)
        p1[s : s + b].copy_(pc[:, :, 0:2])
        cenl = cen
        if lp:
            A1 = buf["a1l"][: b * N].copy_(A1)
            cenl = buf["cenl"][:b].copy_(cen)
        # the chunk's neighbour rows run by run, each run slot-major (kk, b, G): the max over a
        # group's neighbours is then an elementwise max over kk contiguous slabs, and the
        # centroid term broadcasts over the leading dimension (both ~20-40 % faster than over
        # an inner dimension, measured)
        idx = buf["idx"]
        for j in range(len(runs)):
            a, e, kk, o = runs[j][0], runs[j][1], runs[j][2], runs[j][3]
            dst = idx[b * o : b * (o + (e - a) * kk)].view(kk, b, e - a)
            torch.index_select(lead[j], 1, bb, out=dst).add_(off.view(1, b, 1))
        G = torch.index_select(A1, 0, idx[: b * R1], out=buf["g1"][: b * R1])
        F3 = f1[s : s + b]
        m1 = buf["m1"][:b] if lp else F3  # the max over neighbours goes straight into f1
        for r in runs:
            a, e, kk, o = r[0], r[1], r[2], r[3]
            GL = G[b * o : b * (o + (e - a) * kk)]
            G4 = GL.view(kk, b, e - a, c1_)
            torch.maximum(G4, cenl[:, a:e], out=G4)
            H = torch.mm(GL, W2l, out=buf["h1"][: b * (e - a) * kk * c2_].view(b * (e - a) * kk, c2_))
            torch.amax(H.view(kk, b, e - a, c2_), [0], False, out=m1[:, a:e])
        # the centroid term W2 (c - b1) after the max, then ReLU less b2
        F = F3.view(b * S1, c2_)
        if lp:
            F.copy_(m1.view(b * S1, c2_))
        torch.maximum(F.addmm_(cen.view(b * S1, c1_), W2f, beta=1, alpha=-1), nb2, out=F)


@_scripted
def _fast_sa2_head(f1f: torch.Tensor, p1f: torch.Tensor, P: int, bins: torch.Tensor, c2: torch.Tensor,
                   n2: torch.Tensor, runs2: list[list[int]], W3f: torch.Tensor, W3uv: torch.Tensor, nb3: torch.Tensor,
                   W4t: torch.Tensor, nb4: torch.Tensor, W5f: torch.Tensor, W5uv: torch.Tensor, b5: torch.Tensor,
                   W6t: torch.Tensor, b6: torch.Tensor, W7t: torch.Tensor, b7: torch.Tensor, W8t: torch.Tensor,
                   b8: torch.Tensor, W9t: torch.Tensor, b9: torch.Tensor, buf: dict[str, torch.Tensor],
                   out: torch.Tensor) -> None:
    """SA2 (as SA1: runs, max(., centroid term), biases folded), SA3 and the head of
    `ZephyrScorer._fast`, P hypotheses at a time, into `out`."""
    M = bins.shape[0]
    S2, R2 = c2.shape[1], n2.shape[1]
    S1 = f1f.shape[0] // M
    c3_, c4_ = W3f.shape[1], W4t.shape[1]
    for s in range(0, M, P):
        b = min(P, M - s)
        bb = bins[s : s + b]
        r0, r1 = s * S1, (s + b) * S1
        f1, p1 = f1f[r0:r1], p1f[r0:r1]
        a2 = torch.mm(f1, W3f, out=buf["a2"][: b * S1]).addmm_(p1, W3uv)  # first layer per point
        off = (torch.arange(b, device=f1f.device, dtype=n2.dtype) * S1)[:, None]
        i2 = buf["i2"][:b]
        ic2 = buf["ic2"][:b]
        torch.index_select(n2, 0, bb, out=i2).add_(off)
        torch.index_select(c2, 0, bb, out=ic2).add_(off)
        G = torch.index_select(a2, 0, i2.view(-1), out=buf["g2"][: b * R2])
        q2 = torch.index_select(p1, 0, ic2.view(-1), out=buf["q2"][: b * S2])
        cen2 = torch.addmm(nb3, q2, W3uv, out=buf["cen2"][: b * S2])
        H = buf["h2"][: b * R2]
        f2 = buf["f2"][:b]
        G3, H3, C3 = G.view(b, R2, c3_), H.view(b, R2, c4_), cen2.view(b, S2, c3_)
        for r in runs2:
            a, e, kk, o = r[0], r[1], r[2], r[3]
            G4 = G3[:, o : o + (e - a) * kk].view(b, e - a, kk, c3_)
            torch.maximum(G4, C3[:, a:e].unsqueeze(2), out=G4)
        torch.mm(G, W4t, out=H)
        for r in runs2:
            a, e, kk, o = r[0], r[1], r[2], r[3]
            torch.amax(H3[:, o : o + (e - a) * kk].view(b, e - a, kk, c4_), [2], False, out=f2[:, a:e])
        F2 = f2.view(b * S2, c4_)
        torch.maximum(F2.addmm_(cen2, W4t, beta=1, alpha=-1), nb4, out=F2)  # ReLU less b4, as SA1
        # SA3 (group all, absolute positions) and the head
        h = torch.addmm(b5, F2, W5f, out=buf["h5"][: b * S2]).addmm_(q2, W5uv).relu_()
        h6 = torch.mm(h, W6t, out=buf["h6"][: b * S2])
        h = torch.amax(h6.view(b, S2, -1), [1], False, out=buf["h7"][:b]).add_(b6).relu_()
        h = torch.addmm(b7, h, W7t).relu_()
        h = torch.addmm(b8, h, W8t).relu_()
        out[s : s + b] = torch.addmm(b9, h, W9t)[:, 0]


def exact_cascade(scorer, feats, scores: np.ndarray, n: int, subsets: int = 0, subset_fraction: float = 0.75,
                  seed: int = 0) -> np.ndarray:
    """`scores` with its n best finite entries replaced by the exact network's scores and every
    other finite entry moved below the lowest of those (order kept), so that the ranking (argmax,
    top-k) follows the exact rating first. -inf (pruned) stays -inf.

    `subsets` > 0: the exact score is the mean over the full point set and that many random
    subsets (`subset_fraction` of the points, fixed `seed`). The exact grouping depends on which
    points farthest point sampling picks; averaging over several samples takes out part of that
    noise (docs/notes/scorer.md, fifth session).
    """
    finite = np.isfinite(scores)
    top = np.argsort(-scores, kind="stable")[: min(int(n), int(finite.sum()))]
    if len(top) == 0:
        return scores
    f = feats[torch.as_tensor(top)]
    exact = scorer.score(f, exact=True).cpu().numpy().astype(np.float64)
    if subsets > 0:
        rng = np.random.default_rng(seed)
        n_pts = f.shape[1]
        k = max(1, int(round(subset_fraction * n_pts)))
        for _ in range(int(subsets)):
            idx = torch.as_tensor(np.sort(rng.choice(n_pts, k, replace=False)))
            exact += scorer.score(f[:, idx], exact=True).cpu().numpy().astype(np.float64)
        exact /= 1 + int(subsets)
    out = scores.copy()
    out[top] = exact
    rest = finite.copy()
    rest[top] = False
    return move_below(out, rest)


_BLOCK = 128
"""Hypotheses per block of the fast path's SA2, SA3 and head."""
_PART = 1024
"""Hypotheses per `_fast` call at most: its per-hypothesis buffers grow with the count."""
_WORK: list[dict] = []
_WORK_LOCK = threading.Lock()


def _slot_major(grp: Grouping) -> list[torch.Tensor]:
    """SA1's neighbour lists of a `bucketed_grouping`, each run slot-major: (kk, V, centroids)
    per run, as `_fast_sa1` gathers them."""
    return [grp.n1[:, o : o + (e - a) * kk].view(-1, e - a, kk).permute(2, 0, 1).contiguous()
            for a, e, kk, o in _run_rows(grp.buckets, grp.n1)]


def _run_rows(buckets: tuple, flat: torch.Tensor) -> list[tuple[int, int, int, int]]:
    """(first centroid, last + 1, neighbours, first row) of each run of a `bucketed_grouping`
    level, whose flat neighbour lists `flat` (V, R) the runs must fill exactly."""
    runs, off = [], 0
    for a, e, kk in buckets:
        runs.append((a, e, kk, off))
        off += (e - a) * kk
    if flat.ndim != 2 or off != flat.shape[1]:
        raise ValueError("grouping is not in the fast path's form (bucketed_grouping)")
    return runs


def _work_buffers(n: int) -> list[dict]:
    """n sets of fast-path work buffers, kept between calls: fresh multi-MB tensors page-fault
    on every call (measured: sub + relu 0.12 s into a fresh tensor, 0.012 s in place). Use
    under `_WORK_LOCK`."""
    while len(_WORK) < n:
        _WORK.append({})
    return _WORK[:n]


def _buffer(ws: dict, name: str, shape: tuple, like: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    """A (shape) view of the work buffer `name` in `ws`, grown (never shrunk) when too small."""
    dtype = dtype or like.dtype
    n = int(np.prod(shape))
    t = ws.get(name)
    if t is None or t.numel() < n or t.dtype != dtype or t.device != like.device:
        t = ws[name] = like.new_empty(n, dtype=dtype)
    return t[:n].view(shape)


def _workers(x: torch.Tensor) -> int:
    return 1 if x.device.type != "cpu" else max(1, min(torch.get_num_threads(), 8))


class _single_threaded_ops:
    """Context: torch intra-op threads = 1, restored on exit."""

    def __enter__(self):
        self.n = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        torch.set_num_threads(self.n)


def _bf16_ok() -> bool:
    """bfloat16 matmuls pay off only where the CPU has native bf16 (oneDNN says so)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def n_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def save_scorer(net: ZephyrScorer, path: Path, meta: dict | None = None) -> None:
    """Weights + architecture in one small file (state dict in float32, written atomically)."""
    import io

    from app.core.io import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(
        {
            "format": "zephyr-scorer-v1",
            "in_channels": net.in_channels,
            "variant": net.variant,
            "state_dict": {k: v.detach().cpu() for k, v in net.state_dict().items()},
            "meta": meta or {},
        },
        buf,
    )
    atomic_write_bytes(Path(path), buf.getvalue())


def average_scorers(paths: list[str | Path]) -> ZephyrScorer:
    """One scorer whose parameters and BatchNorm statistics are the mean of the saved ones (a
    uniform "model soup"). It costs one network at inference, unlike an ensemble. It works for
    runs that share the architecture and the seed's initialisation (run 5 and run 10 of
    docs/notes/scorer.md); averaging unrelated runs can land between their minima."""
    if len(paths) < 2:
        raise AppError("averaging needs at least two weights files")
    nets = [load_scorer(p) for p in paths]
    first = nets[0]
    for p, n in zip(paths[1:], nets[1:], strict=True):
        if (n.in_channels, n.variant) != (first.in_channels, first.variant):
            raise AppError(f"{p} is a {n.variant} scorer with {n.in_channels} channels, "
                           f"{paths[0]} a {first.variant} one with {first.in_channels}: they cannot be averaged")
    out = ZephyrScorer(in_channels=first.in_channels, variant=first.variant)
    states = [n.state_dict() for n in nets]
    avg = {}
    for k, v in states[0].items():
        avg[k] = torch.stack([st[k].float() for st in states]).mean(0).to(v.dtype) if v.is_floating_point() else v
    out.load_state_dict(avg)
    out.meta = {"averaged_from": [str(p) for p in paths], "sources_meta": [n.meta for n in nets]}
    return out.eval()


def load_scorer(path: str | Path | None = None, device: str | torch.device | None = None) -> ZephyrScorer:
    """The shipped scorer (assets/scorer/zephyr_scorer.pt) or another saved one, in eval mode.

    CPU by default; `device="cuda"` (or "auto": CUDA when available) puts it on a GPU.
    """
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise AppError(f"scorer weights not found at {path}; train them with `python -m app train` "
                       "or pass the path of a saved scorer")
    try:
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - torch's unpickler raises many types for a foreign file
            raise ValueError((str(e).strip().splitlines() or [type(e).__name__])[-1]) from None
        net = ZephyrScorer(in_channels=int(blob["in_channels"]), variant=str(blob["variant"]))
        net.load_state_dict(blob["state_dict"])
    except (KeyError, TypeError, RuntimeError, ValueError, OSError, EOFError, pickle.UnpicklingError) as e:
        raise AppError(f"{path} is not a saved ZePHyR scorer ({e}); re-train or re-download it") from None
    net.meta = dict(blob.get("meta", {}))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device is not None:
        if str(device).startswith("cuda") and not torch.cuda.is_available():
            raise AppError("a GPU was asked for but torch sees none; leave the device out for CPU")
        net = net.to(device)
    return net.eval()
