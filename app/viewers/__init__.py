"""Viewers: a viser page, rerun recordings and PNG overlays of scored pose hypotheses.

Each backend lives in its own module and imports its heavy library (viser, rerun, OpenCV) only
when used, so `import app.viewers` stays cheap:

- `app.viewers.run_folder`: the run folder format (`save_run_frame`, `load_run`), written by the
  estimator and the demo, read by the viser page.
- `app.viewers.viser_page`: `serve(run_dir, port, host)` behind `python -m app view`.
- `app.viewers.rerun_log`: `open_recording`, `log_frame`, `log_estimate`, `log_grasp_trial`,
  `close` for `--record FILE.rrd`.
- `app.viewers.pictures`: `hypotheses_overlay(...)`, the paper's Figure 1 style picture.
"""
