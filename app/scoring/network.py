"""The ZePHyR scoring network: PointNet++ (single-scale grouping, `app.scoring.architecture`)
over point differences, as an nn.Module for training and the reference forward.

`ZephyrScorer.score` (eval mode) rates with the fused inference path of `app.scoring.fast_path`
on a precomputed grouping (`app.scoring.grouping`): the same weights, far less work per
hypothesis on a CPU.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from app.scoring.architecture import DROPOUT, FC, N_COORDS, SA1, SA2, SA3_MLP
from app.scoring.fast_path import bf16_ok, score_fast
from app.scoring.grouping import (
    Grouping,
    ViewGroupings,
    bucketed_grouping,
    exact_grouping,
    model_grouping,
    reference_grouping,
    view_groupings,
)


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


def _pool_groups(x: torch.Tensor) -> torch.Tensor:
    """Max over each group's last axis. `amax` at inference: the same values without finding
    the indices as `max(...).values` does; in training `max`, whose gradient goes to one
    member of a tie, as the shipped weights were trained."""
    return x.max(-1).values if torch.is_grad_enabled() and x.requires_grad else x.amax(-1)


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
            f1 = _pool_groups(_apply_cf(self.sa1, g).view(-1, B, S1, K1))  # (32, B, S1)
            # SA2
            x1 = torch.cat([p1, f1], 0)
            p2 = _gather_cf(p1, grouping.c2)  # (2, B, S2)
            g = _gather_cf(x1, grouping.n2).view(-1, B, S2, K2)
            g = torch.cat([g[:k] - p2[..., None], g[k:]], 0).view(-1, B, S2 * K2)
            f2 = _pool_groups(_apply_cf(self.sa2, g).view(-1, B, S2, K2))  # (64, B, S2)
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
            return score_fast(x, bucketed_grouping(grouping).to(dev), None, self._fast_weights(x), chunk)
        finally:
            self.train(was_training)

    @torch.no_grad()
    def score_point_sets(self, features: torch.Tensor, point_sets: list) -> list[torch.Tensor]:
        """The exact network's scores (B,) of `features` (B, N, C) on each of `point_sets`
        (None: all N points; else an index tensor of the points kept), in eval mode.

        Sets of one size are grouped in one batch: farthest point sampling is ~150 small steps
        whatever the batch, so grouping 2 x 16 hypotheses costs little more than 16. Each set's
        groups, and so its scores, are the ones it gets alone, bit for bit (tests/test_scorer_network.py).
        """
        x = torch.as_tensor(features, dtype=torch.float32)
        sets = [x if idx is None else x[:, idx] for idx in point_sets]
        if self.variant == "pointnet" or len(x) == 0:
            return [self.score(s, exact=True) for s in sets]
        out: list = [None] * len(sets)
        b = len(x)
        for n in sorted({s.shape[1] for s in sets}):
            same = [i for i, s in enumerate(sets) if s.shape[1] == n]
            g = exact_grouping(torch.cat([sets[i] for i in same]))
            for j, i in enumerate(same):
                part = Grouping(*(t[j * b : (j + 1) * b] for t in (g.c1, g.n1, g.c2, g.n2)))
                out[i] = self.score(sets[i], grouping=part)
        return out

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
        return score_fast(x, views.fast().to(x.device), views.assign(poses).to(x.device), self._fast_weights(x), chunk)

    def _fast_weights(self, x: torch.Tensor) -> dict:
        """BatchNorm-folded, transposed weights of the fast path (once per `score` call)."""
        (W1, b1), (W2, b2) = (_fold(layer) for layer in self.sa1)
        (W3, b3), (W4, b4) = (_fold(layer) for layer in self.sa2)
        (W5, b5), (W6, b6) = (_fold(layer) for layer in self.sa3)
        (W7, b7), (W8, b8) = (_fold(layer, use_bias=True) for layer in self.fc)
        k = N_COORDS
        lp = self.low_precision and x.device.type == "cpu" and bf16_ok()

        def T(m):
            return m.t().contiguous()

        # the fast path keeps SA1's and SA2's outputs less their biases b2, b4 (see `fast_path`);
        # the next layer adds them back: W (f + b) = W f + W b
        b3 = b3 + W3[:, k:] @ b2
        b5 = b5 + W5[:, k:] @ b4
        return dict(lp=lp, dt=torch.bfloat16 if lp else x.dtype, b1=b1, b2=b2, b3=b3, b4=b4, b5=b5, b6=b6,
                    b7=b7, b8=b8, b9=self.out.bias.detach(), W1t=T(W1), W1uv=T(W1[:, :k]),
                    W2l=T(W2).to(torch.bfloat16 if lp else x.dtype), W3uv=T(W3[:, :k]), W3f=T(W3[:, k:]),
                    W4t=T(W4), W5uv=T(W5[:, :k]), W5f=T(W5[:, k:]), W6t=T(W6), W7t=T(W7), W8t=T(W8),
                    W9t=T(self.out.weight.detach()))
