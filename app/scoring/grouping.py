"""Sampling and grouping of the set abstractions: which points each centroid pools over.

Two ways to group, same weights:

* exact (`exact_grouping`): farthest point sampling and ball query on each hypothesis's own
  normalised (u, v), as in the paper. Costly on a CPU (FPS and the N x 128 distance matrix per
  hypothesis dominate), so it is the reference, not the default.
* precomputed per object (`view_groupings`, `model_grouping`): computed once at registration
  from the model points; every hypothesis reuses the same indices. The model points under a pose
  project to (u, v) without changing which ones are close on the surface, so the groups are
  nearly the ones the image would give, and shared indices turn the gathers into one
  `index_select` over the whole batch. The network is trained with the per-view grouping (see
  docs/notes/scorer.md for the measured cost of each).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from app.geometry.sphere import SCORER_TURN, fibonacci_sphere
from app.scoring.architecture import N_COORDS, SA1, SA2
from app.scoring.script import scripted
from app.scoring.threads import single_threaded_ops


@scripted
def _fps_steps(xyz: torch.Tensor, cols: list[torch.Tensor], far: torch.Tensor, dist: torch.Tensor, idx: torch.Tensor,
               steps: int) -> None:
    """`steps` picks of farthest point sampling into `idx` (one call: no Python, no GIL between
    the ~6 small ops of each pick; `app.scoring.script`)."""
    d = torch.empty_like(dist)
    t = torch.empty_like(dist)
    for i in range(steps):
        idx[:, i] = far
        at = far[:, None]
        torch.sub(cols[0], cols[0].gather(1, at), out=d)
        d.mul_(d)
        for k in range(1, len(cols)):
            torch.sub(cols[k], cols[k].gather(1, at), out=t)
            t.mul_(t)
            d.add_(t)
        torch.minimum(dist, d, out=dist)
        far = dist.argmax(1)


def farthest_point_sample(xyz: torch.Tensor, n: int) -> torch.Tensor:
    """(B, N, D) -> (B, n) indices of farthest point sampling, vectorised over the batch.

    Starts from the point farthest from the set's mean, so the result does not depend on the
    order of the points (up to exact ties). With n >= N every point is returned once, then the
    first ones repeat. The distances are summed coordinate by coordinate into reused buffers:
    the same sums as `((xyz - c) ** 2).sum(-1)`, bit for bit, 4x faster (a reduction over a
    last dimension of 2 was most of each step; docs/notes/speed.md).
    """
    B, N, D = xyz.shape
    idx = torch.empty(B, n, dtype=torch.long, device=xyz.device)
    d_mean = ((xyz - xyz.mean(1, keepdim=True)) ** 2).sum(-1)
    dist = torch.full((B, N), float("inf"), device=xyz.device, dtype=xyz.dtype)
    _fps_steps()(xyz, [xyz[..., k].contiguous() for k in range(D)], d_mean.argmax(1), dist, idx, min(n, N))
    if n > N:
        idx[:, N:] = idx[:, : n - N] if n - N <= N else idx[:, :1]
    return idx


def ball_query(xyz: torch.Tensor, centers: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """Up to k nearest points of `xyz` (B, N, D) within `radius` of each of `centers` (B, S, D).

    Returns (B, S, k) indices: a centroid's points within the radius, the k nearest of them
    where there are more, slots left over padded with one of them (the nearest point when none
    is inside). Every user of a group max-pools over it (or dedupes it), so a group is a set:
    its order and its padding do not change a score, bit for bit
    (tests/test_scorer_network.py). So the mask gives the groups, and only the rare centroid
    with more than k points inside pays for a `topk` over all N (docs/notes/speed.md).
    """
    B, N, _ = xyz.shape
    S = centers.shape[1]
    k = min(k, N)
    d = torch.cdist(centers, xyz).view(B * S, N)
    row, col = (d <= radius).nonzero(as_tuple=True)  # row-major: each centroid's points in index order
    cnt = torch.bincount(row, minlength=B * S)  # cheaper than summing the bool mask
    rank = torch.arange(len(row), device=d.device) - (cnt.cumsum(0) - cnt)[row]
    first = torch.empty(B * S, dtype=torch.long, device=d.device)
    at0 = rank == 0
    first[row[at0]] = col[at0]
    empty = (cnt == 0).nonzero().flatten()
    if len(empty):
        first[empty] = torch.topk(d[empty], 1, dim=-1, largest=False).indices[:, 0]
    out = first[:, None].expand(-1, k).contiguous()
    fits = (rank < k) & (cnt[row] <= k)
    out[row[fits], rank[fits]] = col[fits]
    over = (cnt > k).nonzero().flatten()
    if len(over):
        out[over] = torch.topk(d[over], k, dim=-1, largest=False, sorted=True).indices
    return out.view(B, S, k)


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

    `_compact_rows` pads every centroid to the largest distinct-neighbour count of the object,
    more than twice the distinct rows. Here each grouping's centroids are reordered by their own
    distinct count rounded up to a multiple of `step`, and the centroid of rank r in every
    grouping gets the largest of those counts at rank r (`_runs`). Runs of equal count then have
    the same shape in all V groupings, so hypotheses of different viewing directions share one
    chunk of work, for a few more rows than each view's own runs would need (row counts in
    docs/notes/scorer.md). SA2 is done the same way (`step2`); its centroids may be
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
    with torch.no_grad(), single_threaded_ops():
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


def view_groupings(points: np.ndarray | torch.Tensor, n_views: int = 42, n_angles: int = 1) -> ViewGroupings:
    """Precompute groupings of the model points for `n_views` directions x `n_angles` in-plane
    angles (see ViewGroupings). The shipped weights were trained with n_angles = 1."""
    p = torch.as_tensor(np.asarray(points, dtype=np.float32))
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
        raise ValueError(f"model points must have shape (N, 3), got {tuple(p.shape)}")
    d = torch.as_tensor(fibonacci_sphere(n_views, SCORER_TURN), dtype=torch.float32)
    helper = torch.where(d[:, :1].abs() < 0.9, torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([[0.0, 1.0, 0.0]]))
    a0 = torch.nn.functional.normalize(torch.cross(d, helper, dim=1), dim=1)
    b0 = torch.cross(d, a0, dim=1)
    th = torch.arange(n_angles, dtype=torch.float32) * (np.pi / n_angles)
    a = torch.cos(th)[None, :, None] * a0[:, None] + torch.sin(th)[None, :, None] * b0[:, None]  # (V, A, 3)
    b = torch.cross(d[:, None].expand_as(a), a, dim=2)
    a, b = a.reshape(-1, 3), b.reshape(-1, 3)
    uv = torch.stack([p @ a.T, p @ b.T], -1).transpose(0, 1).contiguous()  # (V*A, N, 2)
    uv = (uv - uv.mean(1, keepdim=True)) / uv.std(1, keepdim=True, correction=0).clamp_min(1e-9)
    with torch.no_grad(), single_threaded_ops():  # 128 tiny sequential steps: barriers cost more
        g = _grouping_from_positions(uv, SA1[1], SA2[1])
    return ViewGroupings(d, torch.stack([a0, b0], 1), n_angles, g)


def reference_grouping(features: torch.Tensor, which: int = 0) -> Grouping:
    """A shared grouping from the (u, v) of one hypothesis, for callers without model points."""
    return exact_grouping(features[which : which + 1])

