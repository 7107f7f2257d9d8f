"""Controllers and learning agents on the revealed plants: the paper's CLF-QP and ECBF-CLF-QP, and rollouts."""

from agents.clf_qp import CLFQP, ECBFCLFQP, PAPER_CLF_SETTINGS
from agents.rollout import Trajectory, rollout

__all__ = ["CLFQP", "ECBFCLFQP", "PAPER_CLF_SETTINGS", "Trajectory", "rollout"]
