"""`python -m app.viewers.timing`: medians of the viewers' costs on a synthetic 640x480 frame.

Measures what a user waits for: writing/reading a run frame, the Figure-1 overlay, logging one
estimate to rerun, and serving the viser page (scene + GUI built, before any browser connects).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from app.core.timing import median_time
from app.viewers import rerun_log
from app.viewers.pictures import hypotheses_overlay
from app.viewers.run_folder import load_run, save_run_frame
from app.viewers.synthetic import make_synthetic_frame
from app.viewers.viser_page import serve


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--hypotheses", type=int, default=1100)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    kw = make_synthetic_frame(args.width, args.height, args.hypotheses, args.seed)
    f, m, e = kw["frame"], kw["model"], kw["estimate"]
    out: dict = {
        "width": args.width,
        "height": args.height,
        "hypotheses": args.hypotheses,
        "model_points": len(m.points),
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        out["save_run_frame_s"] = median_time(lambda: save_run_frame(tmp / "run", **kw, name="f"), args.repeats)
        out["load_run_s"] = median_time(lambda: load_run(tmp / "run"), args.repeats)
        for k in (20, 100):
            out[f"overlay_top{k}_s"] = median_time(
                lambda k=k: hypotheses_overlay(
                    f.rgb, f.K, m.points, e.hypotheses.T_cam_obj, e.hypothesis_scores, chosen_T=e.T_cam_obj, top_k=k
                ),
                args.repeats,
            )

        def log_one():
            with rerun_log.recording(tmp / "x.rrd", "zephyr-timing") as rec:
                rerun_log.log_estimate(rec, f, m, e, 0, gt=kw["gt_T_cam_obj"], T_world_cam=kw["T_world_cam"])

        out["rerun_log_estimate_s"] = median_time(log_one, args.repeats)
        out["rrd_bytes"] = (tmp / "x.rrd").stat().st_size

        def start_stop():
            page = serve(tmp / "run", port=0, block=False, verbose=False)
            page.stop()

        out["viser_serve_s"] = median_time(start_stop, max(1, args.repeats // 2))
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
