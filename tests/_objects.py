"""Small generated test objects shared by several test files."""

from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image

SIDE_COLORS = np.array(
    [[220, 40, 40], [40, 200, 60], [40, 70, 220], [230, 210, 40], [200, 60, 200], [40, 200, 210]], np.uint8
)
EXTENTS = (0.08, 0.06, 0.05)


def textured_box(extents=EXTENTS, cell=32) -> trimesh.Trimesh:
    """A box with one flat colour per side, through a 3x2 texture atlas."""
    ex = np.asarray(extents) / 2
    verts, faces, uvs = [], [], []
    atlas = np.zeros((2 * cell, 3 * cell, 3), np.uint8)
    k = 0
    for axis in range(3):
        for sign in (-1, 1):
            a1, a2 = [i for i in range(3) if i != axis]
            quad = []
            for s1, s2 in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis], p[a1], p[a2] = sign * ex[axis], s1 * ex[a1], s2 * ex[a2]
                quad.append(p)
            quad = np.array(quad)
            n = np.cross(quad[1] - quad[0], quad[2] - quad[0])
            quad = quad[[0, 1, 2, 3] if n[axis] * sign > 0 else [0, 3, 2, 1]]
            r, c = divmod(k, 3)
            atlas[r * cell : (r + 1) * cell, c * cell : (c + 1) * cell] = SIDE_COLORS[k]
            u0, u1 = (c * cell + 4) / (3 * cell), ((c + 1) * cell - 4) / (3 * cell)
            vt, vb = 1 - (r * cell + 4) / (2 * cell), 1 - ((r + 1) * cell - 4) / (2 * cell)
            base = 4 * len(verts)
            verts.append(quad)
            uvs.append([[u0, vb], [u1, vb], [u1, vt], [u0, vt]])
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
            k += 1
    img = Image.fromarray(atlas)
    vis = trimesh.visual.TextureVisuals(uv=np.concatenate(uvs), image=img)
    return trimesh.Trimesh(np.concatenate(verts), np.array(faces), visual=vis, process=False)
