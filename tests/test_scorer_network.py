"""The scoring network: architecture, invariances, the fast inference path, shipped weights."""

from __future__ import annotations

import argparse
import json
import threading

import numpy as np
import pytest
import torch

from app.cli import main
from app.commands import bench
from app.core.errors import AppError
from app.geometry.transforms import random_rotation
from app.scoring import fast_path, script
from app.scoring.grouping import (
    Grouping,
    ball_query,
    bucketed_grouping,
    compact_grouping,
    exact_grouping,
    farthest_point_sample,
    model_grouping,
    reference_grouping,
    view_groupings,
)
from app.scoring.network import ZephyrScorer
from app.scoring.weights import DEFAULT_WEIGHTS, load_scorer, n_parameters, save_scorer


def _randomise_bn(net: ZephyrScorer, seed: int = 0) -> ZephyrScorer:
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.copy_(torch.rand(m.num_features, generator=g) - 0.5)
            m.running_var.copy_(0.5 + torch.rand(m.num_features, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(m.num_features, generator=g))
            m.bias.data.copy_(0.2 * torch.rand(m.num_features, generator=g) - 0.1)
        if isinstance(m, torch.nn.Linear):
            m.bias.data.copy_(0.1 * torch.randn(m.out_features, generator=g))
    return net.eval()


def _features(m: int, n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(m, n, 7, generator=g)


def test_parameter_count_matches_method():
    assert n_parameters(ZephyrScorer()) == 26_657  # method.md: ~27k (26,657 measured there)
    assert n_parameters(ZephyrScorer(variant="pointnet")) < 30_000


def test_fps_spreads_points_and_ball_query_respects_radius():
    g = torch.Generator().manual_seed(1)
    xyz = torch.rand(2, 300, 2, generator=g)
    idx = farthest_point_sample(xyz, 16)
    assert idx.shape == (2, 16) and all(len(set(r.tolist())) == 16 for r in idx)
    c = torch.gather(xyz, 1, idx[..., None].expand(-1, -1, 2))
    nb = ball_query(xyz, c, 0.1, 8)
    d = (torch.gather(xyz, 1, nb.reshape(2, -1, 1).expand(-1, -1, 2)).view(2, 16, 8, 2) - c[:, :, None]).norm(dim=-1)
    assert (d <= 0.1 + 1e-6).all()
    assert (nb == idx[..., None]).any(-1).all()  # a centroid of the set is in its own group


def _ball_query_reference(xyz, centers, radius, k):
    """The paper's ball query (the k nearest, sorted, padded with the nearest)."""
    k = min(k, xyz.shape[1])
    dk, ik = torch.topk(torch.cdist(centers, xyz), k, dim=-1, largest=False, sorted=True)
    return torch.where(dk > radius, ik[..., :1], ik)


def _as_sets(nb: torch.Tensor) -> torch.Tensor:
    v = torch.sort(nb, -1).values
    dup = torch.zeros_like(v, dtype=torch.bool)
    dup[..., 1:] = v[..., 1:] == v[..., :-1]
    return torch.where(dup, -1, v).sort(-1).values


def test_ball_query_groups_the_sets_of_the_papers_query():
    g = torch.Generator().manual_seed(3)
    xyz = torch.cat([torch.randn(4, 300, 2, generator=g), 0.02 * torch.randn(4, 60, 2, generator=g)], 1)
    centers = torch.cat([xyz[:, :40], torch.full((4, 3, 2), 9.0)], 1)  # dense (> k inside) and empty groups
    nb = ball_query(xyz, centers, 0.2, 32)
    ref = _ball_query_reference(xyz, centers, 0.2, 32)
    counts = (torch.cdist(centers, xyz) <= 0.2).sum(-1)
    assert (counts > 32).any() and (counts == 0).any() and ((counts > 0) & (counts <= 32)).any()
    assert nb.shape == ref.shape
    assert torch.equal(_as_sets(nb), _as_sets(ref))


def test_point_sets_grouped_together_score_as_each_alone():
    net = _randomise_bn(ZephyrScorer())
    x = _features(5, 400, seed=8)
    rng = np.random.default_rng(9)
    sets = [None] + [torch.as_tensor(np.sort(rng.choice(400, 300, replace=False))) for _ in range(3)]
    got = net.score_point_sets(x, sets)
    assert len(got) == 4
    for s, g in zip(sets, got, strict=True):
        assert torch.equal(g, net.score(x if s is None else x[:, s], exact=True))


def test_exact_scores_do_not_depend_on_the_order_within_a_group():
    net = _randomise_bn(ZephyrScorer())
    x = _features(6, 500, seed=4)
    g = exact_grouping(x)
    p1 = torch.argsort(torch.rand(g.n1.shape, generator=torch.Generator().manual_seed(5)), -1)
    p2 = torch.argsort(torch.rand(g.n2.shape, generator=torch.Generator().manual_seed(6)), -1)
    shuffled = Grouping(g.c1, torch.gather(g.n1, -1, p1), g.c2, torch.gather(g.n2, -1, p2))
    ref_n1 = _ball_query_reference(x[..., :2].contiguous(), torch.gather(x[..., :2], 1, g.c1[..., None].expand(-1, -1, 2)),
                                   0.2, 32)
    with torch.no_grad():
        a = net(x, g)
        assert torch.equal(a, net(x, shuffled))
        assert torch.equal(a, net(x, Grouping(g.c1, ref_n1, g.c2, g.n2)))


def _fps_reference(xyz, n):
    """Farthest point sampling as first written: the whole (B, N, D) difference per step."""
    B, N, _ = xyz.shape
    idx = torch.empty(B, n, dtype=torch.long)
    far = ((xyz - xyz.mean(1, keepdim=True)) ** 2).sum(-1).argmax(1)
    dist = torch.full((B, N), float("inf"))
    for i in range(n):
        idx[:, i] = far
        dist = torch.minimum(dist, ((xyz - xyz[torch.arange(B), far][:, None, :]) ** 2).sum(-1))
        far = dist.argmax(1)
    return idx


@pytest.mark.parametrize("dims", [2, 3])
def test_fps_picks_the_points_of_the_reference_formulation(dims):
    g = torch.Generator().manual_seed(dims)
    xyz = torch.randn(6, 700, dims, generator=g)
    assert torch.equal(farthest_point_sample(xyz, 64), _fps_reference(xyz, 64))


@pytest.mark.parametrize("variant", ["pointnet2", "pointnet"])
def test_output_invariant_to_point_order(variant):
    torch.manual_seed(0)
    net = _randomise_bn(ZephyrScorer(variant=variant))
    x = _features(6, 400)
    perm = torch.randperm(400)
    with torch.no_grad():
        a = net(x)  # exact grouping: FPS starts at the point farthest from the mean
        b = net(x[:, perm])
    assert torch.allclose(a, b, atol=1e-5), (a - b).abs().max()


def test_shared_grouping_invariant_to_point_order():
    torch.manual_seed(0)
    net = _randomise_bn(ZephyrScorer())
    pts = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    x = _features(5, 500)
    perm = np.random.default_rng(1).permutation(500)
    a = net.score(x, model_points=pts)
    b = net.score(x[:, torch.as_tensor(perm)], model_points=pts[perm])
    assert torch.allclose(a, b, atol=1e-5)


def test_fast_path_matches_network_in_eval_mode():
    torch.manual_seed(0)
    net = _randomise_bn(ZephyrScorer())
    x = _features(37, 700)  # not a multiple of the chunk size
    grp = model_grouping(np.random.default_rng(0).normal(size=(700, 3)))
    with torch.no_grad():
        ref = net(x, grp)
    fast = net.score(x, grouping=grp, chunk=8)
    assert fast.shape == (37,)
    assert torch.allclose(ref, fast, atol=1e-5, rtol=1e-4), (ref - fast).abs().max()
    net.low_precision = True  # bf16 for the widest matmul: looser, ranking must hold
    lp = net.score(x, grouping=grp)
    assert (lp - ref).abs().max() < 0.05 * ref.std() + 1e-3
    assert net.training is False


def test_bucketed_grouping_keeps_each_group_and_drops_padding():
    """The fast path's grouping of two views: centroids reordered into runs of equal padded
    size common to both, each group's neighbour set unchanged, SA2 following the new order,
    fewer rows than one common padding; hypotheses of either view in one chunk."""
    torch.manual_seed(0)
    net = _randomise_bn(ZephyrScorer())
    x = _features(21, 700)  # normal (u, v): dense groups in the middle, sparse ones outside
    views = [reference_grouping(x, 0), reference_grouping(x, 1)]
    grp = Grouping(*(torch.cat([getattr(g, f) for g in views]) for f in ("c1", "n1", "c2", "n2")))
    b = bucketed_grouping(grp, step=4, step2=2)
    padded = compact_grouping(grp).n1
    assert len(b.buckets) > 1 and b.n1.shape[1] < padded.shape[1] * padded.shape[2]
    assert len(b.buckets2) > 1
    for v in range(2):
        where = {int(c): i for i, c in enumerate(grp.c1[v])}  # centroid point -> original position
        old_of_new = torch.tensor([where[int(c)] for c in b.c1[v]])
        o = 0
        for a, e, kk in b.buckets:
            assert kk % 4 == 0 or kk == padded.shape[2]
            rows = b.n1[v, o : o + (e - a) * kk].view(e - a, kk)
            for j in range(a, e):
                assert set(rows[j - a].tolist()) == set(grp.n1[v, old_of_new[j]].tolist())
            o += (e - a) * kk
        assert o == b.n1.shape[1]
        # SA2: the same (centroid, neighbour set) pairs, in the centroids' new order
        old2 = {int(c): set(n.tolist()) for c, n in zip(grp.c2[v], grp.n2[v], strict=True)}
        new2, o = {}, 0
        for a, e, kk in b.buckets2:
            rows = b.n2[v, o : o + (e - a) * kk].view(e - a, kk)
            for j in range(a, e):
                new2[int(old_of_new[b.c2[v, j]])] = set(old_of_new[rows[j - a]].tolist())
            o += (e - a) * kk
        assert new2 == old2
    bins = torch.tensor([0, 1] * 10 + [1])
    with torch.no_grad():
        ref = net(x, Grouping(grp.c1[bins], grp.n1[bins], grp.c2[bins], grp.n2[bins]))
    w = net._fast_weights(x)
    ws: dict = {}
    small = fast_path.score_fast_part(x[:5], bucketed_grouping(grp, step=16), bins[:5], w, chunk=4, ws=ws)  # grows
    fast = fast_path.score_fast_part(x, b, bins, w, chunk=8, ws=ws)
    assert torch.allclose(fast, ref, atol=1e-5, rtol=1e-4), (fast - ref).abs().max()
    assert torch.allclose(small, ref[:5], atol=1e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="fast path"):
        fast_path.score_fast_part(x, grp, bins, w)


def test_scripted_fast_path_matches_its_plain_python_fallback(monkeypatch):
    """The fast path's loops run as TorchScript (no GIL) and, where TorchScript cannot compile,
    as the same functions in plain Python: identical scores either way, with two job threads,
    partial chunks and blocks, and hypotheses of several viewing directions."""
    torch.manual_seed(0)
    net = _randomise_bn(ZephyrScorer())
    g = torch.Generator().manual_seed(3)
    pts = torch.randn(400, 3, generator=g) * torch.tensor([0.08, 0.05, 0.03])
    views = view_groupings(pts.numpy())
    poses = np.tile(np.eye(4), (37, 1, 1))
    poses[:, :3, :3] = torch.linalg.qr(torch.randn(37, 3, 3, generator=g))[0].numpy()
    assert len(set(views.assign(poses).tolist())) > 5
    x = _features(37, 400, seed=4)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        scripted = net.score(x, views=views, poses=poses, chunk=8)
        assert isinstance(fast_path._fast_sa1(), torch.jit.ScriptFunction)
        monkeypatch.setattr(script, "USE_TORCHSCRIPT", False)
        assert fast_path._fast_sa1() is fast_path._fast_sa1.__wrapped__
        plain = net.score(x, views=views, poses=poses, chunk=8)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(scripted, plain)
    # no source files to compile from (e.g. a zipped install): a warning, then plain Python
    monkeypatch.setattr(script, "USE_TORCHSCRIPT", True)
    monkeypatch.setattr(script, "_SCRIPTED", {})

    def no_source(fn):
        raise OSError("could not get source code")

    monkeypatch.setattr(torch.jit, "script", no_source)
    with pytest.warns(RuntimeWarning, match="plain Python"):
        assert fast_path._fast_sa1() is fast_path._fast_sa1.__wrapped__
    with torch.no_grad():
        ref = net(x, views.per_hypothesis(poses))  # the training forward on the same groupings
    assert torch.allclose(scripted, ref, atol=1e-5, rtol=1e-4), (scripted - ref).abs().max()


def test_score_accepts_numpy_and_empty_and_rejects_bad_shapes():
    net = ZephyrScorer().eval()
    assert net.score(np.zeros((0, 50, 7), np.float32)).shape == (0,)
    with pytest.raises(ValueError, match="shape"):
        net.score(torch.zeros(3, 50, 6))


def test_save_load_roundtrip(tmp_path):
    torch.manual_seed(0)
    net = _randomise_bn(ZephyrScorer())
    save_scorer(net, tmp_path / "w.pt", {"note": "test"})
    back = load_scorer(tmp_path / "w.pt")
    x = _features(4, 300)
    assert torch.allclose(net.score(x), back.score(x))
    assert back.meta["note"] == "test"
    assert (tmp_path / "w.pt").stat().st_size < 1_000_000


def test_averaged_scorer_is_the_mean_of_the_saved_ones(tmp_path, capsys):
    """`train --average A B --out C` (the shipped weights are two runs averaged): every
    parameter and BatchNorm statistic is the mean, the file loads and scores, and scorers of
    different variants are refused with a clear message."""
    torch.manual_seed(0)
    a, b = _randomise_bn(ZephyrScorer(), 0), _randomise_bn(ZephyrScorer(), 1)
    save_scorer(a, tmp_path / "a.pt")
    save_scorer(b, tmp_path / "b.pt")
    assert main(["train", "--average", str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--out", str(tmp_path / "c.pt")]) == 0
    c = load_scorer(tmp_path / "c.pt")
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    for k in sa:
        if sa[k].is_floating_point():
            assert torch.allclose(sc[k], (sa[k] + sb[k]) / 2), k
    k = next(k for k in sa if sa[k].is_floating_point() and not torch.allclose(sa[k], sb[k]))
    assert not torch.allclose(sc[k], sa[k])  # a real mean, not a copy of the first
    assert torch.isfinite(c.score(_features(3, 200))).all()
    assert c.meta["averaged_from"] == [str(tmp_path / "a.pt"), str(tmp_path / "b.pt")]
    save_scorer(_randomise_bn(ZephyrScorer(variant="pointnet")), tmp_path / "p.pt")
    assert main(["train", "--average", str(tmp_path / "a.pt"), str(tmp_path / "p.pt"), "--out", str(tmp_path / "d.pt")]) != 0
    assert "cannot be averaged" in capsys.readouterr().err
    assert not (tmp_path / "d.pt").exists()


def test_load_errors_are_user_errors(tmp_path):
    with pytest.raises(AppError, match="not found"):
        load_scorer(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(AppError, match="not a saved"):
        load_scorer(tmp_path / "bad.pt")


def test_shipped_weights_load_and_score_on_cpu():
    assert DEFAULT_WEIGHTS.is_file(), "assets/scorer/zephyr_scorer.pt must ship with the product"
    assert DEFAULT_WEIGHTS.stat().st_size < 1_000_000
    net = load_scorer()
    assert next(net.parameters()).device.type == "cpu" and not net.training
    x = _features(20, 500)
    s = net.score(x, model_points=np.random.default_rng(0).normal(size=(500, 3)))
    assert s.shape == (20,) and torch.isfinite(s).all()


def test_view_groupings_match_the_training_forward_and_the_exact_statistics():

    torch.manual_seed(0)
    net = _randomise_bn(ZephyrScorer())
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(400, 3)).astype(np.float32) * [0.05, 0.03, 0.02]
    T = np.repeat(np.eye(4)[None], 24, 0)
    T[:, :3, :3] = random_rotation(rng, 24)
    T[:, 2, 3] = 0.6
    views = view_groupings(pts)
    # features whose (u, v) are the orthographic projection under each pose
    cam = np.einsum("mij,nj->mni", T[:, :3, :3], pts)
    uv = cam[..., :2]
    uv = (uv - uv.mean(1, keepdims=True)) / uv.std(1, keepdims=True)
    x = torch.cat([torch.as_tensor(uv, dtype=torch.float32), torch.randn(24, 400, 5)], -1)
    fast = net.score(x, views=views, poses=T)
    with torch.no_grad():
        ref = net(x, views.per_hypothesis(T))
    assert torch.allclose(fast, ref, atol=1e-5)
    # the precomputed balls hold about as many distinct points as the exact (u, v) balls
    uniq = lambda n: np.mean([len(set(r.tolist())) for r in n.reshape(-1, n.shape[-1])])  # noqa: E731
    exact_n = uniq(exact_grouping(x).n1)
    view_n = uniq(views.per_hypothesis(T).n1)
    assert 0.6 * exact_n < view_n < 1.5 * exact_n, (exact_n, view_n)


def test_bench_scoring_reports_the_issue_keys_and_the_estimators_rating_time(tmp_path):
    """`bench scoring` JSON: features / scoring / rating (fast + exact top-n) per hypothesis count,
    the matrix multiply of the same size, peak memory."""
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    out = tmp_path / "s.json"
    assert bench.run(p.parse_args(["scoring", "--points", "200", "--repeats", "1", "--no-exact", "--threads", "1",
                                   "--json", str(out)])) == 0
    r = json.loads(out.read_text())
    for key in ("features_s", "scoring_s", "rating_s"):
        assert set(r[key]) == {"100", "1100"} and all(v > 0 for v in r[key].values())
    assert r["gemm_s"] > 0 and r["peak_rss_mb"] > 0 and r["exact_top_n"] > 0
    assert r["rating_s"]["1100"] > 0.5 * r["scoring_s"]["1100"]


def test_fast_path_parts_and_concurrent_callers_agree(monkeypatch):
    """Scores do not depend on how the batch is cut into parts (`_PART`), and two Python
    threads scoring at once (the work buffers are shared between calls) get their own answers."""
    torch.manual_seed(0)
    net = _randomise_bn(ZephyrScorer())
    grp = model_grouping(np.random.default_rng(0).normal(size=(300, 3)))
    xa, xb = _features(23, 300, seed=1), _features(17, 300, seed=2)
    ref_a, ref_b = net.score(xa, grouping=grp), net.score(xb, grouping=grp)
    monkeypatch.setattr(fast_path, "_PART", 4)
    assert torch.allclose(net.score(xa, grouping=grp), ref_a, atol=1e-6)
    got = {}

    def score(name, x):
        got[name] = [net.score(x, grouping=grp) for _ in range(3)]

    threads = [threading.Thread(target=score, args=("a", xa)), threading.Thread(target=score, args=("b", xb))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(torch.allclose(s, ref_a, atol=1e-6) for s in got["a"])
    assert all(torch.allclose(s, ref_b, atol=1e-6) for s in got["b"])
