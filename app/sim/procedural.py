"""Seeded procedural household-like objects: trimesh meshes with UV texture images.

Why procedural: the product must run with no external model folder, and the scorer needs many
objects it can be trained on and disjoint ones it is tested on. Shapes are boxes, cans, bottles,
mugs and noisy convex blobs, 5-20 cm; textures come from noise, stripes, text and patterns, so a
can with a printed label is geometrically symmetric but visually asymmetric, as a soup can is.

Every mesh is in metres, centred on its bounding-box centre, with revolved shapes around +z.
`export_obj` writes OBJ + MTL + PNG that both PyBullet (tinyobjloader; texture via
`loadTexture` + `changeVisualShape`) and trimesh read back with the texture.

Texture atlas layouts (image rows from the top; OBJ `vt` has v up, converted on export):
- revolved shapes: the side in the top 3/4 of the image, the two caps side by side below;
- boxes and blobs: a 3 x 2 grid of cells, one per face direction (cube projection).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

KINDS = ("box", "can", "bottle", "mug", "blob")
STYLES = ("label", "bands", "pattern", "noise", "plain", "lowtex")
"""label: print with text and a logo (breaks rotational symmetry); bands: horizontal bands only
(keeps a can's rotational symmetry); pattern/noise: all-over prints; plain: one colour;
lowtex: one colour with faint noise (LM-O-like)."""

_WORDS = ("SOUP", "TOMATO", "BEANS", "COCOA", "CRUNCH", "MILK", "OAT", "TEA", "RICE", "SALT",
          "MAX", "ZEST", "NOVA", "KIWI", "LUX", "FRESH", "ORGANIC", "500g", "NEW!", "EXTRA")


@dataclass
class ProceduralObject:
    """A generated object: the mesh (metres, with UVs) and its texture image."""

    mesh: "object"
    """trimesh.Trimesh with `visual = TextureVisuals(uv, image)`."""
    texture: np.ndarray
    """(H, W, 3) uint8 RGB texture image."""
    kind: str
    style: str
    geometric_symmetry: dict
    """BOP-style symmetries of the bare shape (mm), ignoring the print."""
    visual_symmetry: dict | None
    """BOP-style symmetries that also keep the print unchanged (what models_info gets), or None."""


# ----------------------------------------------------------------------------- textures
def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    """n saturated-ish colours from random hues (uint8 (n, 3))."""
    import cv2

    hsv = np.stack(
        [rng.uniform(0, 180, n), rng.uniform(90, 255, n), rng.uniform(90, 255, n)], axis=1
    ).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0].astype(np.uint8)


def _value_noise(rng: np.random.Generator, size: int, octaves: int = 4) -> np.ndarray:
    """Smooth multi-octave noise in [0, 1], (size, size) float32."""
    import cv2

    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 4 * 2**o
        g = rng.random((cells, cells)).astype(np.float32)
        out += amp * cv2.resize(g, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.5
    out /= total
    return np.clip((out - out.min()) / max(float(np.ptp(out)), 1e-6), 0, 1)


def _blend(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    return (a[None, None, :] * (1 - w[..., None]) + b[None, None, :] * w[..., None]).astype(np.uint8)


def _text_overlay(img: np.ndarray, rng: np.random.Generator, region: tuple[int, int, int, int]) -> None:
    """Random words and a logo inside region (x0, y0, x1, y1), drawn in place."""
    import cv2

    x0, y0, x1, y1 = region
    w, h = x1 - x0, y1 - y0
    col = tuple(int(c) for c in _palette(rng, 1)[0])
    cx, cy = x0 + int(rng.uniform(0.15, 0.35) * w), y0 + int(rng.uniform(0.3, 0.7) * h)
    r = int(min(w, h) * rng.uniform(0.08, 0.15))
    if rng.random() < 0.5:
        cv2.circle(img, (cx, cy), r, col, -1, cv2.LINE_AA)
        cv2.circle(img, (cx, cy), max(r // 2, 2), tuple(255 - c for c in col), -1, cv2.LINE_AA)
    else:
        cv2.rectangle(img, (cx - r, cy - r), (cx + r, cy + r), col, -1)
        cv2.line(img, (cx - r, cy - r), (cx + r, cy + r), tuple(255 - c for c in col), max(r // 4, 2))
    fonts = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX)
    n_lines = int(rng.integers(2, 5))
    for i in range(n_lines):
        word = " ".join(rng.choice(_WORDS, size=int(rng.integers(1, 3))))
        scale = float(h) / 150.0 * rng.uniform(0.6, 1.3)
        color = tuple(int(c) for c in _palette(rng, 1)[0] // (2 if rng.random() < 0.5 else 1))
        org = (x0 + int(rng.uniform(0.4, 0.6) * w), y0 + int((i + 1) * h / (n_lines + 1)))
        cv2.putText(img, word, org, fonts[int(rng.integers(len(fonts)))], scale, color,
                    max(1, int(scale * 2)), cv2.LINE_AA)


def make_texture(rng: np.random.Generator, style: str, size: int = 512, bands_only: bool = False) -> np.ndarray:
    """An RGB uint8 texture image of `style` (see STYLES)."""
    import cv2

    if style == "plain":
        return np.broadcast_to(_palette(rng, 1)[0], (16, 16, 3)).copy()
    if style == "lowtex":
        base = _palette(rng, 1)[0].astype(np.float32)
        n = (_value_noise(rng, 64, 3) - 0.5) * 16.0
        return np.clip(base[None, None] + n[..., None], 0, 255).astype(np.uint8)
    cols = _palette(rng, 3)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    if style == "bands" or bands_only:
        freq = rng.uniform(3, 9)
        w = (np.sin(2 * np.pi * freq * yy + rng.uniform(0, 6.3)) > rng.uniform(-0.4, 0.4)).astype(np.float32)
        img = _blend(cols[0], cols[1], w)
        return img
    if style == "noise":
        img = _blend(cols[0], cols[1], _value_noise(rng, size, 5))
        spots = _value_noise(rng, size, 3) > 0.7
        img[spots] = cols[2]
        return img
    if style == "pattern":
        kind = int(rng.integers(3))
        if kind == 0:  # checker
            k = int(rng.integers(6, 16))
            w = ((np.floor(xx * k) + np.floor(yy * k)) % 2).astype(np.float32)
            img = _blend(cols[0], cols[1], w)
        elif kind == 1:  # dots
            img = np.broadcast_to(cols[0], (size, size, 3)).copy()
            step = int(rng.integers(24, 64))
            for y in range(step // 2, size, step):
                for x in range(step // 2 + (y // step % 2) * step // 2, size, step):
                    cv2.circle(img, (x, y), step // 3, tuple(int(c) for c in cols[1]), -1, cv2.LINE_AA)
        else:  # diagonal stripes
            a = rng.uniform(0, np.pi)
            f = rng.uniform(6, 20)
            w = (np.sin(2 * np.pi * f * (np.cos(a) * xx + np.sin(a) * yy)) > 0).astype(np.float32)
            img = _blend(cols[0], cols[1], w)
        _text_overlay(img, rng, (0, int(0.25 * size), size, int(0.6 * size)))
        return img
    if style == "label":
        img = _blend(cols[0], cols[1], 0.25 * _value_noise(rng, size, 3))
        band = (yy > rng.uniform(0.05, 0.2)) & (yy < rng.uniform(0.55, 0.7))
        img[band] = (0.8 * img[band] + 0.2 * cols[2]).astype(np.uint8)
        _text_overlay(img, rng, (int(rng.uniform(0.0, 0.4) * size), int(0.1 * size),
                                 int(rng.uniform(0.6, 1.0) * size), int(0.7 * size)))
        return img
    raise ValueError(f"unknown texture style {style!r}; choose one of {STYLES}")


def _cap_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Metallic-looking concentric rings (for can lids)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size - 0.5
    r = np.sqrt(xx**2 + yy**2)
    g = 150 + 60 * np.sin(2 * np.pi * r * rng.uniform(6, 14))
    return np.repeat(g[..., None], 3, axis=2).astype(np.uint8)


# ----------------------------------------------------------------------------- geometry
class _Builder:
    """Accumulates vertices, UVs (image coordinates, v down) and faces of several parts."""

    def __init__(self) -> None:
        self.v: list[np.ndarray] = []
        self.uv: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.n = 0

    def add(self, v: np.ndarray, uv: np.ndarray, f: np.ndarray) -> None:
        self.v.append(np.asarray(v, np.float64))
        self.uv.append(np.asarray(uv, np.float64))
        self.f.append(np.asarray(f, np.int64) + self.n)
        self.n += len(v)

    def mesh(self, texture: np.ndarray):
        import trimesh
        from PIL import Image

        v = np.concatenate(self.v)
        uv_img = np.concatenate(self.uv)
        f = np.concatenate(self.f)
        # Drop zero-area triangles (poles of revolved profiles).
        tri = v[f]
        area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        f = f[area > 1e-12]
        centre = 0.5 * (v.min(0) + v.max(0))
        v = v - centre
        uv = np.stack([uv_img[:, 0], 1.0 - uv_img[:, 1]], axis=1)  # OBJ/trimesh: v up
        visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture))
        return trimesh.Trimesh(vertices=v, faces=f, visual=visual, process=False)


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    """Two triangles per quad of a rows x cols vertex grid, ordered (i along rows = profile)."""
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (i * cols + j).ravel()
    b = a + 1
    c = a + cols + 1
    d = a + cols
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _revolve(b: _Builder, r: np.ndarray, z: np.ndarray, n_theta: int, v_range: tuple[float, float]) -> None:
    """Surface of revolution of the profile (r_k, z_k) around +z; outward when z rises at r > 0."""
    theta = np.linspace(0, 2 * np.pi, n_theta + 1)
    rr, tt = np.meshgrid(r, theta, indexing="ij")
    zz = np.repeat(z[:, None], n_theta + 1, axis=1)
    v = np.stack([rr * np.cos(tt), rr * np.sin(tt), zz], axis=-1).reshape(-1, 3)
    s = np.concatenate([[0], np.cumsum(np.hypot(np.diff(r), np.diff(z)))])
    s = s / max(s[-1], 1e-12)
    uu = np.repeat((theta / (2 * np.pi))[None], len(r), axis=0)
    vv = v_range[1] - s[:, None] * (v_range[1] - v_range[0]) + 0 * uu  # profile start at the bottom
    b.add(v, np.stack([uu.ravel(), vv.ravel()], 1), _grid_faces(len(r), n_theta + 1))


def _disk(b: _Builder, radius: float, z: float, n_theta: int, up: bool, cell: tuple[float, float, float, float]) -> None:
    """A flat cap; `cell` (u0, v0, u1, v1) is where its planar UV map goes in the atlas."""
    theta = np.linspace(0, 2 * np.pi, n_theta, endpoint=False)
    ring = np.stack([radius * np.cos(theta), radius * np.sin(theta), np.full(n_theta, z)], 1)
    v = np.concatenate([[[0, 0, z]], ring])
    u0, v0, u1, v1 = cell
    uv = np.stack([u0 + (0.5 + 0.5 * v[:, 0] / radius) * (u1 - u0), v0 + (0.5 - 0.5 * v[:, 1] / radius) * (v1 - v0)], 1)
    k = np.arange(n_theta)
    k1 = (k + 1) % n_theta
    f = np.stack([np.zeros(n_theta, int), 1 + k, 1 + k1], 1) if up else np.stack([np.zeros(n_theta, int), 1 + k1, 1 + k], 1)
    b.add(v, uv, f)


def _cube_uv(v: np.ndarray, f: np.ndarray):
    """Unmerge vertices per face and give each face a planar UV in its 3 x 2 atlas cell."""
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    axis = np.argmax(np.abs(n), axis=1)
    sign = np.take_along_axis(n, axis[:, None], 1)[:, 0] > 0
    cell = axis * 2 + sign.astype(int)  # 0..5
    lo, hi = v.min(0), v.max(0)
    ext = np.maximum(hi - lo, 1e-9)
    pv = tri.reshape(-1, 3)
    ax = np.repeat(axis, 3)
    a1, a2 = (ax + 1) % 3, (ax + 2) % 3
    s = (pv[np.arange(len(pv)), a1] - lo[a1]) / ext[a1]
    t = (pv[np.arange(len(pv)), a2] - lo[a2]) / ext[a2]
    c = np.repeat(cell, 3)
    cu, cv = c % 3, c // 3
    margin = 0.02
    uv = np.stack([(cu + margin + (1 - 2 * margin) * s) / 3.0, (cv + margin + (1 - 2 * margin) * (1 - t)) / 2.0], 1)
    return pv, uv, np.arange(len(pv)).reshape(-1, 3)


def _box(b: _Builder, ext: np.ndarray, n_sub: int = 4) -> None:
    """Six subdivided faces, each mapped upright into its 3 x 2 atlas cell."""
    hx, hy, hz = ext / 2
    # (origin, a, b) with a x b = outward normal.
    faces = [
        ((-hx, -hy, hz), (2 * hx, 0, 0), (0, 2 * hy, 0)),  # +z top
        ((-hx, hy, -hz), (2 * hx, 0, 0), (0, -2 * hy, 0)),  # -z bottom
        ((-hx, -hy, -hz), (2 * hx, 0, 0), (0, 0, 2 * hz)),  # -y front
        ((hx, hy, -hz), (-2 * hx, 0, 0), (0, 0, 2 * hz)),  # +y back
        ((hx, -hy, -hz), (0, 2 * hy, 0), (0, 0, 2 * hz)),  # +x right
        ((-hx, hy, -hz), (0, -2 * hy, 0), (0, 0, 2 * hz)),  # -x left
    ]
    s, t = np.meshgrid(np.linspace(0, 1, n_sub + 1), np.linspace(0, 1, n_sub + 1), indexing="ij")
    s, t = s.ravel(), t.ravel()
    for k, (o, a, bb) in enumerate(faces):
        o, a, bb = map(np.asarray, (o, a, bb))
        v = o + s[:, None] * a + t[:, None] * bb
        cu, cv = k % 3, k // 3
        uv = np.stack([(cu + 0.01 + 0.98 * s) / 3.0, (cv + 0.01 + 0.98 * (1 - t)) / 2.0], 1)
        b.add(v, uv, _grid_faces(n_sub + 1, n_sub + 1)[:, ::-1])  # s-major grid: flip to face outward


def _tube_along(b: _Builder, path: np.ndarray, radius: float, n_ring: int, cell: tuple[float, float, float, float]) -> None:
    """A closed-ring tube along a polyline `path` (K, 3) (a mug handle), UVs in `cell`."""
    t = np.gradient(path, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0])
    n1 = np.cross(t, ref)
    bad = np.linalg.norm(n1, axis=1) < 1e-6
    n1[bad] = np.cross(t[bad], [1.0, 0, 0])
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(t, n1)
    phi = np.linspace(0, 2 * np.pi, n_ring + 1)
    v = path[:, None] + radius * (np.cos(phi)[None, :, None] * n1[:, None] + np.sin(phi)[None, :, None] * n2[:, None])
    u0, v0, u1, v1 = cell
    uu, vv = np.meshgrid(np.linspace(u0, u1, len(path)), np.linspace(v0, v1, n_ring + 1), indexing="ij")
    f = _grid_faces(len(path), n_ring + 1)
    # Orientation: make normals point away from the path.
    vv3 = v.reshape(-1, 3)
    tri = vv3[f]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre = np.repeat(path, n_ring + 1, axis=0)[f[:, 0]]
    if np.mean(np.sum(nrm * (tri[:, 0] - centre), axis=1)) < 0:
        f = f[:, ::-1]
    b.add(vv3, np.stack([uu.ravel(), vv.ravel()], 1), f)


_Z_FLIP = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]  # 180 deg about x


def _sym_cont_z(flip: bool) -> dict:
    out = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    if flip:
        out["symmetries_discrete"] = [_Z_FLIP]
    return out


BOX_SYMMETRY_TOL_M = 0.002
"""Two box extents closer than this count as equal for the box's symmetries: turning the box so
that they swap moves its surface by at most half of it (1 mm), below any sensor's noise and
every MSSD threshold, so the turned pose cannot be told apart and must not count as an error."""


def _box_rotations() -> np.ndarray:
    """The 24 proper rotations that map the axes onto the axes (signed permutation matrices)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return np.array(out)


def _sym_box(ext: np.ndarray, tol: float = BOX_SYMMETRY_TOL_M) -> dict:
    """The proper rotations (other than the identity) that map a centred box of extents `ext`
    (metres) onto itself: 180 deg about x, y and z when the extents are distinct, plus the
    quarter turns about an axis whose two other extents agree within `tol`, up to the 23 of a
    cube. The three half turns come first, in the order x, y, z."""
    ext = np.asarray(ext, dtype=np.float64)
    Rs = _box_rotations()
    # R maps axis j onto axis perm(j); the box maps onto itself when those extents agree
    maps = [R for R in Rs if not np.allclose(R, np.eye(3))
            and np.all(np.abs(np.abs(R) @ ext - ext) <= tol)]
    half = [R for R in maps if np.allclose(np.abs(R), np.eye(3))]
    half.sort(key=lambda R: int(np.argmax(np.diag(R))))  # 180 about x, y, z: the +1 is at x, y, z
    rest = [R for R in maps if not np.allclose(np.abs(R), np.eye(3))]

    def bop(R):
        T = np.eye(4)
        T[:3, :3] = R
        return [int(v) for v in T.ravel()]

    return {"symmetries_discrete": [bop(R) for R in half + rest]}


def generate(kind: str, seed: int, style: str = "label", size_range: tuple[float, float] = (0.05, 0.2),
             texture_size: int = 512) -> ProceduralObject:
    """Generate one object deterministically from (kind, seed, style)."""
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r}; choose one of {KINDS}")
    if style not in STYLES:
        raise ValueError(f"unknown style {style!r}; choose one of {STYLES}")
    rng = np.random.default_rng([seed, KINDS.index(kind), STYLES.index(style)])
    lo, hi = size_range
    b = _Builder()
    plain = style in ("plain", "lowtex")
    tex = make_texture(rng, style, texture_size)
    geo_sym: dict = {}
    vis_sym: dict | None = None
    n_theta = 48
    if kind == "box":
        ext = np.sort(rng.uniform(max(lo, 0.04), hi * 0.9, 3))[::-1]
        ext = rng.permutation(ext)
        _box(b, ext)
        if not plain:
            # Re-generate the print on each cell so faces differ (front/back not mirrored copies).
            tex = np.concatenate([np.concatenate([make_texture(rng, style, texture_size // 2) for _ in range(3)], 1)
                                  for _ in range(2)], 0)
        geo_sym = _sym_box(ext)
        vis_sym = geo_sym if plain else None
    elif kind in ("can", "bottle"):
        radius = rng.uniform(max(lo / 2, 0.025), min(hi / 3, 0.05))
        height = rng.uniform(max(lo, 2.2 * radius), hi * (0.75 if kind == "can" else 1.0))
        if kind == "bottle":
            height = max(height, 0.12)
            neck_r = radius * rng.uniform(0.3, 0.45)
            zs = np.array([0.0, 0.55, 0.62, 0.72, 0.8, 0.92, 1.0]) * height
            rs = np.array([radius, radius, radius * 0.97, radius * 0.7, neck_r * 1.1, neck_r, neck_r])
            zq = np.linspace(0, height, 40)
            rq = np.interp(zq, zs, rs)
            top_r = neck_r
        else:
            zq = np.linspace(0, height, 12)
            rq = np.full_like(zq, radius)
            rq[0] = rq[-1] = radius * 0.97  # rims
            top_r = radius * 0.97
        _revolve(b, rq, zq, n_theta, (0.0, 0.75))
        _disk(b, top_r, height, n_theta, True, (0.0, 0.75, 0.5, 1.0))
        _disk(b, rq[0], 0.0, n_theta, False, (0.5, 0.75, 1.0, 1.0))
        if not plain:
            side = make_texture(rng, style, texture_size, bands_only=(style == "bands"))
            h3 = texture_size * 3 // 4
            import cv2

            side = cv2.resize(side, (texture_size, h3), interpolation=cv2.INTER_AREA)
            cap = cv2.resize(_cap_texture(rng, texture_size // 2), (texture_size // 2, texture_size - h3))
            caps = np.concatenate([cap, cap[:, ::-1]], axis=1)
            tex = np.concatenate([side, caps], 0)
        geo_sym = _sym_cont_z(flip=(kind == "can"))
        vis_sym = geo_sym if plain else (_sym_cont_z(flip=False) if style == "bands" else None)
    elif kind == "mug":
        r_out = rng.uniform(0.035, min(0.05, hi / 3))
        height = rng.uniform(0.08, min(0.115, hi))
        wall = 0.005
        bottom = 0.008
        rs = np.concatenate([np.linspace(r_out, r_out, 10), [r_out - wall / 2], np.linspace(r_out - wall, r_out - wall, 10),
                             np.linspace(r_out - wall, 0.0, 6)])
        zs = np.concatenate([np.linspace(0, height, 10), [height + 0.001], np.linspace(height, bottom, 10),
                             np.full(6, bottom)])
        _revolve(b, rs, zs, n_theta, (0.0, 0.75))
        _disk(b, r_out, 0.0, n_theta, False, (0.5, 0.75, 1.0, 1.0))
        a = np.linspace(-np.pi / 2 * 0.95, np.pi / 2 * 0.95, 20)
        hr = height * rng.uniform(0.3, 0.4)
        path = np.stack([r_out - 0.004 + hr * 0.8 * np.cos(a), np.zeros_like(a), height / 2 + hr * np.sin(a)], 1)
        _tube_along(b, path, 0.006, 12, (0.0, 0.76, 0.45, 0.99))
        geo_sym = {}
        vis_sym = None
    else:  # blob
        import trimesh

        sphere = trimesh.creation.icosphere(subdivisions=3)
        d = np.asarray(sphere.vertices)
        r = np.ones(len(d))
        for _ in range(6):
            w = rng.normal(size=3) * rng.uniform(1.0, 3.0)
            r += rng.uniform(0.05, 0.18) * np.sin(d @ w + rng.uniform(0, 2 * np.pi))
        scale = rng.uniform(max(lo, 0.05), min(hi, 0.13), 3) / 2
        pts = d * r[:, None] * scale
        hull = trimesh.convex.convex_hull(pts)
        pv, uv, f = _cube_uv(np.asarray(hull.vertices), np.asarray(hull.faces))
        b.add(pv, uv, f)
        if not plain:
            tex = np.concatenate([np.concatenate([make_texture(rng, style, texture_size // 2) for _ in range(3)], 1)
                                  for _ in range(2)], 0)
        geo_sym = {}
        vis_sym = None
    mesh = b.mesh(tex)
    return ProceduralObject(mesh=mesh, texture=tex, kind=kind, style=style, geometric_symmetry=geo_sym,
                            visual_symmetry=vis_sym if vis_sym else None)


# ----------------------------------------------------------------------------- export
def export_obj(mesh, texture: np.ndarray, out_dir: Path, name: str) -> Path:
    """Write NAME.obj + NAME.mtl + NAME.png (metres) into out_dir; returns the OBJ path.

    Written by hand (not trimesh's exporter) so the MTL names exactly one `map_Kd` PNG with a
    white diffuse colour, which is what PyBullet's tiny renderer and trimesh both expect.
    """
    from PIL import Image

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.faces) + 1
    uv = np.asarray(mesh.visual.uv)
    vn = np.asarray(mesh.vertex_normals)
    Image.fromarray(np.ascontiguousarray(texture)).save(out_dir / f"{name}.png")
    (out_dir / f"{name}.mtl").write_text(
        f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {name}.png\n"
    )
    lines = [f"mtllib {name}.mtl", f"o {name}"]
    body = "\n".join(
        ["\n".join(f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in v),
         "\n".join(f"vt {a:.6f} {b:.6f}" for a, b in uv),
         "\n".join(f"vn {a:.5f} {b:.5f} {c:.5f}" for a, b, c in vn),
         f"usemtl {name}",
         "\n".join(f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in f)]
    )
    path = out_dir / f"{name}.obj"
    path.write_text("\n".join(lines) + "\n" + body + "\n")
    return path
