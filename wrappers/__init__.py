"""Certificates, the QP and the safety filter: plant -> Lie derivatives -> ECBF / CLF rows -> one QP -> wrapper.

>>> from wrappers import ECBFSafetyWrapper
>>> safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=[-1.2, -1.32, -1.44, -1.56, -1.68, -1.8])
"""

from wrappers.clf import RESCLF
from wrappers.ecbf import Corollary2Warning, ExponentialCBF
from wrappers.lie_derivatives import LieDerivatives, RelativeDegreeError, lie_derivatives
from wrappers.qp import QPResult, SafetyQP
from wrappers.pole_choice import FeasibilityReport, PoleChoice, PoleChoiceError, choose_poles, feasibility_report
from wrappers.safety_filter import DefaultPolesWarning, ECBFSafetyWrapper, build_barriers

__all__ = [
    "Corollary2Warning",
    "DefaultPolesWarning",
    "ECBFSafetyWrapper",
    "ExponentialCBF",
    "FeasibilityReport",
    "LieDerivatives",
    "PoleChoice",
    "PoleChoiceError",
    "QPResult",
    "RESCLF",
    "RelativeDegreeError",
    "SafetyQP",
    "build_barriers",
    "choose_poles",
    "feasibility_report",
    "lie_derivatives",
]
