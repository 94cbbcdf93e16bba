"""`bench estimate`: the JSON the speed issue asks for, on a tiny dataset in the benchmark's place.

The real figures come from the benchmark datasets (docs/notes/speed.md); here two toy images
with two objects each stand in for `lmo-like`, so that the command, its keys and its check that
both paths give the same poses are exercised on every run of the suite.
"""

import json

from app.cli import main
from app.evaluation.toy import write_toy_dataset


def test_bench_estimate_reports_both_paths_and_the_same_poses(tmp_path, capfd):
    write_toy_dataset(tmp_path / "datasets" / "lmo-like", n_images=2, seed=0, occluder=False)
    out = tmp_path / "bench.json"
    rc = main(["bench", "estimate", "--datasets", str(tmp_path / "datasets"), "--benchmarks", "lmo-like",
               "--images", "2", "--repeats", "1", "--no-hypotheses-scene", "--method", "ppf", "--no-icp",
               "--json", str(out)])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["per_image"]["lmo-like"]["objects"] == [2, 2]
    for key in ("s_per_image", "s_per_object", "baseline_s_per_image", "speedup"):
        assert d[key]["lmo-like"] > 0
    assert d["identical_poses"]["lmo-like"] == "4 of 4"
    assert d["s_per_object"]["lmo-like"] < d["s_per_image"]["lmo-like"]
    assert d["targets_s_per_image"] == {"lmo-like": 6.0} and set(d["met"]) == {"lmo-like"}


def test_the_images_are_spread_over_the_whole_set():
    from app.bench.estimate import spread_images

    ims = [(s, i) for s in range(7) for i in range(10)]
    got = spread_images(ims, 12)
    assert len(got) == len(set(got)) == 12 and got[0] == ims[0] and got[-1] == ims[-1]
    assert len({s for s, _ in got}) == 7  # every scene
    assert spread_images(ims[:5], 12) == ims[:5]
