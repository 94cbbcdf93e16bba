"""Regenerate the PPF and SIFT hypotheses of the first N images of a benchmark dataset with this
checkout and compare them, bit for bit, with a benchmark folder's hypothesis cache.

    python docs/notes/check_generation.py BENCH_DIR DATASET_NAME N

Exit status 1 when any set differs. Used for issue 21 (house.md): the cache of a benchmark run
made before the refactor against the generators after it.
"""

import sys
from pathlib import Path

import numpy as np

from app.bop import BopDataset
from app.estimation.config import EstimatorConfig
from app.estimation.stages import active_sources, generate_source
from app.geometry.scene import Scene
from app.library.library import ObjectLibrary
from app.studies.bop_runner import library_name
from app.studies.hypothesis_cache import CachingGenerator

bench, name, n = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
ds = BopDataset(bench / "datasets" / name)
lib = ObjectLibrary(ds.root / "library")
key_of = CachingGenerator(bench / "cache" / name)
config = EstimatorConfig()
targets = ds.targets("test")
images = sorted({(t.scene_id, t.im_id) for t in targets})[:n]
same = differ = missing = 0
for scene_id, im_id in images:
    scene = Scene(ds.load_frame("test", scene_id, im_id))
    for obj_id in sorted({t.obj_id for t in targets if (t.scene_id, t.im_id) == (scene_id, im_id)}):
        obj = lib.load(library_name(obj_id))
        for source in active_sources(obj, ("ppf", "sift")):
            path = key_of.cache_dir / ("_".join(map(str, key_of.key(scene, obj, source, config))) + ".npz")
            if not path.is_file():
                missing += 1
                continue
            hyps, _, _ = generate_source(scene, obj, source, config)
            with np.load(path) as z:
                ok = (np.array_equal(z["T"], hyps.T_cam_obj) and np.array_equal(z["scores"], hyps.scores)
                      and np.array_equal(z["source"], hyps.source))
            same += ok
            differ += not ok
            if not ok:
                print(f"differs: scene {scene_id} image {im_id} object {obj.name} {source}")
print(f"{name}: {len(images)} images, hypothesis sets identical {same}, different {differ}, not cached {missing}")
sys.exit(1 if differ else 0)
