"""PPF matching settings: the one definition of the generator's options and their defaults
(`app.estimation.config.PPFConfig` is this plus how many poses to keep). Its own module, free of
numpy work, so the command line can read the defaults without loading the generator."""

from __future__ import annotations

from dataclasses import dataclass, field

from app.core.flags import flag
from app.core.validate import positive_int


@dataclass(frozen=True)
class PPFSettings:
    """Matching options (all relative sizes are fractions of the object diameter)."""

    ref_step: int = field(default=5, metadata=flag(
        "--ppf-ref-step", type=positive_int, metavar="K",
        help="every K-th downsampled scene point is a PPF reference point (higher: faster, fewer votes)"))
    """Every k-th downsampled scene point is a reference point (Drost: 1/5)."""
    scene_sampling: float | None = None
    """Scene voxel, x diameter (default: the model's sampling step)."""
    neighbour_margin: float = 0.0
    """Also look up the neighbouring bin of a feature value within this fraction of a bin edge
    (Vidal 2018). Off by default: measured, it cost time and gained no recall
    (docs/notes/hypotheses.md)."""
    remove_plane: bool = True
    """Remove the dominant plane (table) before voting, when it holds >= 20 % of the points."""
    peaks_per_ref: int = 3
    """Accumulator peaks kept per reference point."""
    max_poses: int = 4000
    """Cap on peak poses entering clustering (highest votes kept)."""
    cluster_dist: float = 0.1
    """Translation threshold of pose clustering (model-centre distance, x diameter)."""
    cluster_angle_deg: float = 12.0
    """Rotation threshold of pose clustering."""
    max_clusters: int = 400
    """Clusters re-scored; the best `top_k` are returned."""
    place_quota: int = 5
    """After the re-score's best `place_free` x `top_k`, at most this many more poses per place
    (centres within `place_radius` x diameter) before the others fill up `top_k`
    (`pose_clusters.place_quota_order`); 0: off. Why: poses flush against one large face crowd
    out a small, half-hidden object's place (docs/notes/hypotheses.md, twenty-third session)."""
    place_radius: float = 0.5
    """What counts as one place for `place_quota`, x diameter: centres closer than half a
    diameter put most of the two objects' volumes on each other."""
    place_free: float = 0.5
    """The share of `top_k` taken by the re-score alone before the quota applies: a fully seen
    object's right pose may be the sixth best at its own place."""
    fit_tol: float = 0.04
    """Depth agreement for a model point to count as explained (x diameter, at least 5 mm)."""
    front_tol: float = 0.02
    """A model point more than this (metres) in front of the observed depth violates free space."""
    normal_cos: float = 0.0
    """Minimum cosine between model and observed normal for a point to be explained. 0.0 because
    noisy depth normals fail a tighter check: 0.5 lost oracle recall on both synth presets
    (docs/notes/hypotheses.md)."""
    front_weight: float = 1.0
    """Weight of the free-space violations in the surface-fit re-score."""
    chunk_refs: int = 48
    """Reference points voted per batch (memory and speed, not results). Smaller batches keep
    the accumulator in cache but multiply the numpy calls, each taking the GIL: with two
    objects on two threads 48 was measured faster than 8 (docs/notes/speed.md)."""
    depth_stride: int = 2
    """Every n-th depth pixel becomes a scene point."""
    one_sided_normals: bool = True
    """Scene normals beside missing depth from one-sided differences: a small object's rim,
    where sensors drop depth, keeps its points and normals (`app.geometry.depth`; measured in
    docs/notes/hypotheses.md)."""
    holes_neutral: bool = True
    """In the surface-fit re-score, a model point over missing depth counts neither for nor
    against the pose (up to half of its visible points; `app.hypotheses.surface_fit`)."""
