"""The scorer's fused inference path (eval mode): the same scores as `ZephyrScorer.forward` on a
`bucketed_grouping`, at a fraction of the memory traffic.

BatchNorm is folded into the linear layers; the first linear layer of each set abstraction is
applied per point before the gather (linear commutes with the gather; the centroid offset is
subtracted per group); the bias and ReLU of the second layer move after the max over neighbours
(both are monotone); duplicate neighbours are dropped and centroids run in groups of equal
neighbour count with one run structure for all viewing directions, so that hypotheses of any
direction share a chunk; work buffers are reused across calls, so memory stays flat and no
large allocation page-faults per call.

The loops run as TorchScript (`app.scoring.script`): a scripted function runs its whole loop
without the GIL, so the job threads of `score_fast` do not wait on each other between their
hundreds of small ops (timings in docs/notes/scorer.md).
"""

from __future__ import annotations

import numpy as np
import torch

from app.scoring.architecture import N_COORDS
from app.scoring.grouping import Grouping
from app.scoring.script import scripted
from app.scoring.threads import BufferStock, on_threads, single_threaded_ops


@scripted
def _fast_sa1(xf: torch.Tensor, N: int, B: int, bins: torch.Tensor, c1: torch.Tensor, n1: torch.Tensor,
              runs: list[list[int]], lead: list[torch.Tensor], W1t: torch.Tensor, W1uv: torch.Tensor,
              nb1: torch.Tensor, W2l: torch.Tensor, W2f: torch.Tensor, nb2: torch.Tensor,
              buf: dict[str, torch.Tensor], lp: bool) -> None:
    """SA1 of `score_fast_part`, B hypotheses at a time, into buf["f1"] and buf["p1"].

    First layer per point, gather, max(., centroid term), second layer, max over each group's
    neighbours; one matmul and one max per run of equal neighbour count, so that the run's
    output stays in cache. `lead`: each run's neighbour lists slot-major, (kk, views,
    centroids). The first layer's bias b1 is folded into the centroid term:
    ReLU(a + b1 - c) = max(a, c - b1) - (c - b1). The output is kept less its bias b2:
    ReLU(m - W2 c + b2) - b2 = max(m - W2 c, -b2), one pass; SA2's first layer adds it back
    through its bias (`ZephyrScorer._fast_weights`).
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


@scripted
def _fast_sa2_head(f1f: torch.Tensor, p1f: torch.Tensor, P: int, bins: torch.Tensor, c2: torch.Tensor,
                   n2: torch.Tensor, runs2: list[list[int]], W3f: torch.Tensor, W3uv: torch.Tensor, nb3: torch.Tensor,
                   W4t: torch.Tensor, nb4: torch.Tensor, W5f: torch.Tensor, W5uv: torch.Tensor, b5: torch.Tensor,
                   W6t: torch.Tensor, b6: torch.Tensor, W7t: torch.Tensor, b7: torch.Tensor, W8t: torch.Tensor,
                   b8: torch.Tensor, W9t: torch.Tensor, b9: torch.Tensor, buf: dict[str, torch.Tensor],
                   out: torch.Tensor) -> None:
    """SA2 (as SA1: runs, max(., centroid term), biases folded), SA3 and the head of
    `score_fast_part`, P hypotheses at a time, into `out`."""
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


_BLOCK = 128
"""Hypotheses per block of the fast path's SA2, SA3 and head."""
_PART = 1024
"""Hypotheses per `score_fast_part` call at most: its per-hypothesis buffers grow with the count."""
_PARTS_OF = 2
"""The parts' count is a multiple of this (the cores of the machine we measure on), so two
threads share the work evenly; one thread or more run the very same parts."""
_STOCK = BufferStock(dict)
"""The fast path's work buffers (name -> tensor, grown as needed), kept between calls."""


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


def bf16_ok() -> bool:
    """bfloat16 matmuls pay off only where the CPU has native bf16 (oneDNN says so)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def score_fast(x: torch.Tensor, grp: Grouping, bins: torch.Tensor | None, w: dict, chunk: int) -> torch.Tensor:
    """`score_fast_part` on all of x, split into n contiguous parts for n torch threads; `w`:
    the network's `ZephyrScorer._fast_weights`.

    On a CPU with n > 1 torch threads the parts go to n Python threads, each running its
    ops single-threaded (torch releases the GIL inside ops). The fast path is hundreds of
    small ops; with intra-op parallelism each one ends in a barrier, and on a shared,
    oversubscribed CPU one descheduled thread stalls every barrier (docs/notes/scorer.md).
    Job-level threads have no barriers. torch's thread count is set to 1 for the duration and
    restored. Work buffers are borrowed from a stock kept between calls (`_STOCK`).
    """
    x = x.contiguous()
    M = x.shape[0]
    lead = _slot_major(grp)
    n = max(1, min(_workers(x), M))
    # equal parts of at most _PART hypotheses, their number a multiple of _PARTS_OF: the same
    # parts whatever the thread count, so a score does not depend on it (a part's shape picks
    # the kernels' blocking, and so the last bits)
    q = _PARTS_OF * -(-M // (_PARTS_OF * _PART))
    parts = [slice(i * M // q, (i + 1) * M // q) for i in range(q)]
    parts = [p for p in parts if p.stop > p.start]
    if n <= 1 or len(parts) == 1:
        with _STOCK.borrowed() as ws:
            return torch.cat([score_fast_part(x[p], grp, None if bins is None else bins[p], w, chunk=chunk,
                                              ws=ws, lead=lead) for p in parts] or [x.new_empty(0)])

    def run(i):  # thread i: parts i, i + n, ... (the parts are equal)
        with _STOCK.borrowed() as ws:
            return [score_fast_part(x[p], grp, None if bins is None else bins[p], w, chunk=chunk, ws=ws,
                                    lead=lead) for p in parts[i::n]]

    with single_threaded_ops():
        done = on_threads(run, n)
    return torch.cat([done[j % n][j // n] for j in range(len(parts))])


def score_fast_part(x: torch.Tensor, grp: Grouping, bins: torch.Tensor | None, w: dict, chunk: int = 32,
                    ws: dict | None = None, lead: list | None = None) -> torch.Tensor:
    """Scores of x (M, N, C) on a `bucketed_grouping`; hypothesis i uses grouping bins[i]
    (all the first without `bins`).

    SA1 runs a chunk of hypotheses at a time through work buffers that stay in cache
    (`_fast_sa1`); SA2, SA3 and the head run on blocks of `_BLOCK` hypotheses
    (`_fast_sa2_head`). Both loops are TorchScript (`app.scoring.script`). Every gather
    is one `index_select` over a chunk flattened to rows, so hypotheses of different
    viewing directions share a chunk. ReLU(a - c) is computed as max(a, c) - c: the
    max(a, c) pass replaces a subtraction and a ReLU pass over the widest tensor, and the
    centroid's W c is subtracted once per group after the max over neighbours.
    `w`: `ZephyrScorer._fast_weights`; `ws`: work buffers kept between calls (one dict per
    thread); `lead`: `_slot_major(grp)`, when the caller already has it (it scores in parts).
    """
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
