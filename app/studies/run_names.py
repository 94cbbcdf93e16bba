"""The name of a benchmark run (its CSV under REPORT/runs/): a function of method and configuration.

A benchmark reuses the runs it finds under its output folder, so a run's name must change
exactly when its results may: every setting the method uses is in it. The settings measured so
far have their own short tags (the names of runs made before the configuration had sections,
kept so that those folders are reused):

    METHOD[_PPF][.k<refine top_k>][.a<align>][.s<plane %>][.t[<version>]][.x<exact n>[r<subsets>]][.i<icp>][.c<hash>][.w<weights>][.b<calibration>][.g<version>]

`.k`, `.s` on rated methods (zephyr, handcrafted), `.a`, `.t` on every method with a rater
(oracle too), `.x` on zephyr, `.w` (sha1 of the weights file) on zephyr, `.b<version>` (the choice's
version, `app.estimation.stages.CHOOSER_VERSION`, and the sha1 of the calibration that chooses
among the refined poses, `chooser_tag`) on a rater it has an entry for. Any other setting the
method uses that differs from the defaults goes into `.c`, a short hash of those settings, so
that a default configuration's names carry none. `_PPF` names the PPF settings of the
time-accuracy sweep (`ref_step20`, `default`). `.g` is the generators' version
(`app.hypotheses.GENERATORS_VERSION`) from version 3 on: the same settings gave other hypotheses
before, and a run made then must not be replayed (the names of version 2 carry none). On rated
methods `.t` carries the turns' version (`app.estimation.turns.TURNS_VERSION`, the colour test)
from version 2 on, for the same reason, and the oracle's from version 3 on (it chose its shape
turns by the ground truth before, and takes the closest near turn too since). `.i` names the
refinement's ICP where it is not point-to-plane (`igen`, `ip2p`): the default changed to
generalized, and the runs made before carry none.
"""

from __future__ import annotations

import hashlib
import json

from app.estimation.config import EstimatorConfig
from app.estimation.stages import CHOOSER_VERSION
from app.estimation.turns import TURNS_VERSION
from app.hypotheses import GENERATORS_VERSION

TAGGED = ("refine.top_k", "rating.align_iterations", "rating.support_plane_threshold", "refine.turn_by_colour",
          "rating.exact_top_n", "rating.exact_subsets", "refine.icp_method")
ICP_TAGS = {"generalized": ".igen", "point_to_point": ".ip2p", "point_to_plane": ""}
"""Settings with their own tag (or none, where the method does not use them)."""
RATED = ("zephyr", "handcrafted")


def ppf_label(config: EstimatorConfig) -> str:
    """The sweep's name for its PPF settings: the ones off the defaults, or `default`."""
    return "_".join(f"{k}{v}" for k, v in config.ppf.overrides().items()) or "default"


def _uses(path: str, gen: str, rater: str) -> bool:
    """Whether method `gen+rater` depends on the setting at `path` (tags aside)."""
    section = path.partition(".")[0]
    if path == "threads":
        return False  # where the work runs, not what it gives
    if section == "ppf":
        return gen in ("ppf", "both")
    if section == "sift":
        return gen in ("sift", "both")
    if section == "rating":
        return rater in RATED
    return True  # refine.icp, confidence, seed


def chooser_tag(config: EstimatorConfig, rater: str) -> str:
    """`.b<version><digest>` where the refinement keeps the candidate of highest confidence and the
    calibration has an entry for `rater` (its content's sha1: a refit changes the chosen poses);
    empty where the choice is by rating alone."""
    from app.estimation.confidence import calibration_digest, load_calibration

    setting = config.confidence.calibration
    digest = calibration_digest(setting)
    choosing = config.refine.by_confidence and config.refine.icp and config.refine.top_k > 1
    if not choosing or digest is None or load_calibration(rater, setting) is None:
        return ""
    return f".b{CHOOSER_VERSION}" + digest[:8]


def run_name(method: str, config: EstimatorConfig | None = None, weights_tag: str | None = None,
             sweep: bool = False) -> str:
    """File stem of the run of `method` with `config` (default: the defaults); `weights_tag`: the
    scorer's, `sweep`: a run of the PPF time-accuracy sweep (named by its PPF settings)."""
    config = config or EstimatorConfig()
    gen, _, rater = method.partition("+")
    r, f = config.rating, config.refine
    name = method + (f"_{ppf_label(config)}" if sweep else "")
    plane = r.support_plane_threshold
    if rater in RATED:
        name += f".k{f.top_k}"
    if rater and r.align_iterations:
        name += f".a{r.align_iterations}"
    if rater in RATED and plane is not None:
        name += f".s{round(100 * plane)}"
    if rater and f.turn_by_colour:
        # the oracle's turns changed with version 3 (it takes the closest near turn too)
        name += ".t" + (str(TURNS_VERSION) if TURNS_VERSION > (1 if rater in RATED else 2) else "")
    if rater == "zephyr" and r.exact_top_n:
        name += f".x{r.exact_top_n}" + (f"r{r.exact_subsets}" if r.exact_subsets else "")
    if f.icp:
        name += ICP_TAGS[f.icp_method]
    rest = {p: v for p, v in config.changes().items()
            if p not in TAGGED and _uses(p, gen, rater) and not (sweep and p.startswith("ppf.") and p != "ppf.top_k")}
    if rater in RATED and plane is not None and abs(100 * plane - round(100 * plane)) > 1e-9:
        rest["rating.support_plane_threshold"] = plane  # .s holds whole percent only
    if rest:
        name += ".c" + hashlib.sha1(json.dumps(rest, sort_keys=True, default=str).encode()).hexdigest()[:8]
    if weights_tag and rater == "zephyr":
        name += f".w{weights_tag}"
    if rater in RATED:
        name += chooser_tag(config, rater)
    if GENERATORS_VERSION > 2:
        name += f".g{GENERATORS_VERSION}"
    return name
