"""Evaluation against ground truth: association, alignment (SE3, Sim3, position+yaw, none),
ATE, RPE, drift, NEES, initialisation metrics, plots and comparison reports. numpy, scipy and
matplotlib only."""

from ..errors import EvalError
from .align import ALIGNMENTS, Alignment, align, associate, umeyama
from .evaluate import Evaluation, evaluate, load_estimate, load_gt

__all__ = ["ALIGNMENTS", "Alignment", "EvalError", "Evaluation", "align", "associate", "evaluate",
           "load_estimate", "load_gt", "umeyama"]
