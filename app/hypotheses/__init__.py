"""Pose hypotheses: our vectorised PPF (Drost 2010 + Vidal 2018), SIFT single-match poses, ICP.

Public entry points (docs/design.md):
`build_ppf_model`, `PPFModel` (app.hypotheses.ppf_model), `ppf_hypotheses` (app.hypotheses.ppf);
`build_sift_model`, `SiftModel`, `sift_hypotheses` (app.hypotheses.sift);
`refine_pose`, `refine_poses`, `IcpResult` (app.hypotheses.icp);
`align_hypotheses`, `align_to_depth` (app.hypotheses.align: all hypotheses at once, before rating).
Imported lazily by the callers (`from app.hypotheses.ppf import ...`) so that importing the
package does not pull in OpenCV or Open3D.
"""

GENERATORS_VERSION = 5
"""Raised whenever the generators' output changes for the same settings, and part of every key
and name that stands for their output (hypothesis caches, benchmark runs, the calibration's
evidence), so that nothing made by older generators is replayed. 2: PPF's clustering with a
strict angle threshold (docs/notes/speed.md); 3: PPF's one-sided scene normals and holes-neutral
re-score by default (docs/notes/hypotheses.md, sixteenth session); 4: PPF's table band follows
the sensor's noise (`app.hypotheses.plane`), and the same bump renames what the alignment's
guarded step changed (`app.hypotheses.align.MAX_STEP_PAIRINGS`: it sits between the generators
and the raters and has no version of its own); 5: PPF's place quota (`PPFSettings.place_quota`)."""
