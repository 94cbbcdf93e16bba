"""The Figure-1 overlay: red outline and fill where the true (chosen) pose projects, blue where
the low-scored hypothesis projects."""

import numpy as np
import pytest

from app.geometry.depth import project
from app.viewers._common import score_colors, transform_points
from app.viewers.pictures import hypotheses_overlay
from app.viewers.synthetic import make_synthetic_frame


@pytest.fixture(scope="module")
def synth():
    return make_synthetic_frame(width=160, height=120, n_hyps=4, seed=1)


def _masks(img, color):
    r, g, b = (img[..., c].astype(int) for c in range(3))
    if color == "red":
        return (r > 200) & (g < 60) & (b < 60)
    return (b > 200) & (r < 60) & (g < 60)


def test_score_colors_red_high_blue_low():
    c = score_colors(np.array([0.0, 5.0, 10.0]))
    assert tuple(c[2]) == (255, 0, 0) and tuple(c[0]) == (0, 0, 255)


def test_overlay_colours_where_poses_project(synth, tmp_path):
    f, model, gt = synth["frame"], synth["model"], synth["gt_T_cam_obj"]
    off = gt.copy()
    off[:3, 3] += [0.08, 0.0, 0.0]  # 8 cm along the camera's x: to the image right
    hyps = np.stack([gt, off])
    out = tmp_path / "overlay.png"
    if (tmp_path.parent / "keep").exists():  # debugging aid: look at the picture
        out = tmp_path.parent / "keep" / "overlay.png"
    img = hypotheses_overlay(
        f.rgb, f.K, model.points, hyps, np.array([1.0, 0.0]), chosen_T=gt, top_k=2, out_path=out, colorbar=False
    )
    assert out.is_file() and img.shape == f.rgb.shape and img.dtype == np.uint8
    uv_gt = project(transform_points(gt, model.points), f.K)
    uv_off = project(transform_points(off, model.points), f.K)
    # Filled: the projected centre of the true pose is blended towards red.
    cu, cv = np.round(project(gt[None, :3, 3], f.K)[0]).astype(int)
    before, after = f.rgb[cv, cu].astype(int), img[cv, cu].astype(int)
    assert after[0] - before[0] > 40 and after[1] < before[1] and after[2] < before[2]
    # Red outline near the true pose's silhouette, blue outline near the low-scored one's.
    red, blue = _masks(img, "red"), _masks(img, "blue")
    assert _masks(f.rgb, "red").sum() + _masks(f.rgb, "blue").sum() < red.sum()  # not just the box's faces

    def near(mask, uv, pad=4):
        u0, v0 = np.floor(uv.min(0)).astype(int) - pad
        u1, v1 = np.ceil(uv.max(0)).astype(int) + pad
        sub = mask[max(v0, 0) : v1, max(u0, 0) : u1]
        return int(sub.sum())

    assert near(red, uv_gt) > 20
    assert near(blue, uv_off) > 20
    assert blue[:, : int(uv_gt[:, 0].min()) - 4].sum() == 0  # no blue left of the true pose


def test_overlay_rejects_mismatched_inputs(synth):
    f = synth["frame"]
    with pytest.raises(ValueError, match="scores"):
        hypotheses_overlay(f.rgb, f.K, synth["model"].points, np.eye(4)[None], np.zeros(2))
    with pytest.raises(ValueError, match="uint8"):
        hypotheses_overlay(f.rgb.astype(float), f.K, synth["model"].points, np.eye(4)[None], np.zeros(1))


def test_gripper_glyph_follows_the_grasp_frame():
    """Fingers at x = +-width/2 reaching just past the origin along +z (approach), moved by the pose."""
    from app.viewers._common import FINGER_Z, grasp_segments_batch

    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 deg about z: fingers now along world y
    T[:3, 3] = [0.1, 0.2, 0.3]
    seg = grasp_segments_batch(T[None], np.array([0.06]))
    assert seg.shape == (5, 2, 3)
    left, right = seg[0], seg[1]
    assert np.allclose(left[:, 1], 0.2 - 0.03) and np.allclose(right[:, 1], 0.2 + 0.03)
    assert np.allclose(left[:, 2], 0.3 + np.array(FINGER_Z))
    assert seg[3, 1, 2] < seg[3, 0, 2] < 0.3  # the wrist stem points back along -z


def test_score_scale_ignores_pruned_hypotheses():
    """Pruned hypotheses carry -inf ratings (the demo's runs have them); the viewer's colour
    scale and threshold slider must span the finite ratings, not -inf."""
    import warnings

    from app.viewers._common import finite_range, normalise_scores

    s = np.array([-np.inf, 1.0, 3.0, 2.0])
    lo, hi = finite_range(s)
    assert (lo, hi) == (1.0, 3.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = normalise_scores(s, lo, hi)
    assert t.tolist() == [0.0, 0.0, 1.0, 0.5]
    assert finite_range(np.array([-np.inf])) == (0.0, 1.0)
