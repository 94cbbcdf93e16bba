"""Makes docs/notes/sensor_presets.png: one lmo-like room scene under each sensor preset.

Run from the repository root: PYTHONPATH=. python docs/notes/sensor_presets_png.py [seed]
"""

import sys
import tempfile
from pathlib import Path

import matplotlib
import numpy as np
from PIL import Image

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from app.sim.synth import synthesize  # noqa: E402

PRESETS = ("ideal", "default", "kinect1", "xtion", "d435")


def main(seed: int = 1) -> None:
    fig, ax = plt.subplots(3, len(PRESETS), figsize=(3.2 * len(PRESETS), 7.4))
    with tempfile.TemporaryDirectory() as tmp:
        for i, name in enumerate(PRESETS):
            out = Path(tmp) / name
            synthesize("lmo-like", out, scenes=1, images_per_scene=1, seed=seed, sensor=name, room=True, progress=False)
            rgb = np.asarray(Image.open(out / "test/000000/rgb/000000.png"))
            depth = np.asarray(Image.open(out / "test/000000/depth/000000.png")) * 0.1e-3
            ax[0, i].imshow(rgb)
            ax[0, i].set_title(name)
            ax[1, i].imshow(np.where(depth > 0, depth, np.nan), cmap="turbo", vmin=0.3, vmax=3.0)
            # A 1:1 crop of the clutter: shadows, holes, flying pixels and the depth shift show here.
            ax[2, i].imshow(np.where(depth > 0, depth, np.nan)[200:360, 220:440], cmap="turbo", vmin=0.4, vmax=1.2,
                            interpolation="nearest")
            for a in ax[:, i]:
                a.set_xticks([])
                a.set_yticks([])
    ax[1, 0].set_ylabel("depth 0.3-3 m (white: none)")
    ax[2, 0].set_ylabel("crop, 0.4-1.2 m")
    fig.tight_layout()
    png = Path("docs/notes/sensor_presets.png")
    fig.savefig(png, dpi=72)
    Image.open(png).convert("RGB").quantize(256).save(png, optimize=True)
    print(png, png.stat().st_size // 1024, "KB")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1)
