"""Phase 2: corrections at one site - the PCA subspace, conceptors, residual targets, the residual flow
and its controls, the potent / null split, the corrector artifact."""

from vlashield.correction.conceptors import Conceptor, conceptor_and, conceptor_not, conceptor_or
from vlashield.correction.configuration_correction import CorrectionConfig
from vlashield.correction.corrector import Corrector
from vlashield.correction.subspace import PCASubspace

__all__ = [
    "Conceptor",
    "CorrectionConfig",
    "Corrector",
    "PCASubspace",
    "conceptor_and",
    "conceptor_not",
    "conceptor_or",
]
