"""Certificates, the QP and the safety filter: plant -> Lie derivatives -> ECBF / CLF rows -> one QP -> wrapper.

>>> from wrappers import ECBFSafetyWrapper
>>> safe = ECBFSafetyWrapper(gym.make("CartSpring-v0"), poles=[-1.2, -1.32, -1.44, -1.56, -1.68, -1.8])
"""

from wrappers.action_map import ActionMap, ActionMapError, action_map_of
from wrappers.certificate import BackupCertificate, BackupWarning, ModelMismatchWarning
from wrappers.clf import RESCLF
from wrappers.ecbf import Corollary2Warning, ExponentialCBF
from wrappers.filter_core import SafetyFilter
from wrappers.filter_options import BarrierOptions, CertificateOptions, FilterOptions
from wrappers.filter_parts import DefaultPolesWarning, RevealedModel, StateReader, build_barriers, build_certificate
from wrappers.filter_record import STATUS_CODES, numeric_record
from wrappers.lie_derivatives import LieDerivatives, RelativeDegreeError, lie_derivatives
from wrappers.pole_choice import FeasibilityReport, PoleChoice, PoleChoiceError, choose_poles, feasibility_report
from wrappers.qp import QPResult, SafetyQP
from wrappers.safety_filter import ECBFSafetyWrapper
from wrappers.vector_filter import (
    BatchFilterReport,
    BatchProjection,
    BatchSafetyFilter,
    ECBFSafetyVectorWrapper,
    project_onto_halfspace_box,
)

__all__ = [
    "ActionMap",
    "ActionMapError",
    "BackupCertificate",
    "BackupWarning",
    "BarrierOptions",
    "BatchFilterReport",
    "BatchProjection",
    "BatchSafetyFilter",
    "CertificateOptions",
    "Corollary2Warning",
    "DefaultPolesWarning",
    "ECBFSafetyVecEnv",
    "ECBFSafetyVectorWrapper",
    "ECBFSafetyWrapper",
    "ExponentialCBF",
    "FeasibilityReport",
    "FilterOptions",
    "LieDerivatives",
    "ModelMismatchWarning",
    "PoleChoice",
    "PoleChoiceError",
    "QPResult",
    "RESCLF",
    "RelativeDegreeError",
    "RevealedModel",
    "RobustBackupCertificate",
    "STATUS_CODES",
    "SafetyFilter",
    "SafetyQP",
    "StateReader",
    "action_map_of",
    "build_barriers",
    "build_certificate",
    "choose_poles",
    "feasibility_report",
    "lie_derivatives",
    "numeric_record",
    "project_onto_halfspace_box",
]


def __getattr__(name: str):
    # The stable-baselines3 vector wrapper imports stable-baselines3 (and torch) on first use only.
    if name == "RobustBackupCertificate":  # scipy and the robust kernel on first use
        from wrappers import robust_certificate

        return robust_certificate.RobustBackupCertificate
    if name == "ECBFSafetyVecEnv":
        from wrappers import vector_filter

        return vector_filter.ECBFSafetyVecEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
