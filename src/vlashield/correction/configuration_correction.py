"""``CorrectionConfig``: what ``fit-subspace`` fits at the injection site (saved with the corrector)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CorrectionConfig"]


@dataclass
class CorrectionConfig:
    # Where: the site the correction is written to; None = the injection site `probe` chose (metrics.json)
    site: str | None = None
    # The subspace U_k: principal directions of the site's training activations
    n_components: int = 48
    # Conceptors C = R (R + aperture^-2 I)^-1; None = Jaeger's rule on the training states (conceptors.py)
    aperture: float | None = None

    def validate(self) -> None:
        if self.n_components < 1:
            raise ValueError(f"n_components must be >= 1, got {self.n_components}")
        if self.aperture is not None and not self.aperture > 0:
            raise ValueError(f"aperture must be > 0 or None, got {self.aperture}")
