"""The estimator: hypotheses -> point differences -> scores -> ICP, for one object in one frame."""

from app.estimation.config import EstimatorConfig
from app.estimation.estimator import METHODS, estimate_pose, estimate_poses

__all__ = ["METHODS", "EstimatorConfig", "estimate_pose", "estimate_poses"]
