"""The variants' names, importable without numpy, scipy or numba.

The command line checks ``--models``/``--model`` against these before it
loads the estimators, so a typo is rejected at once; ``_variants.py``
asserts that :data:`VARIANT_NAMES` lists exactly its :data:`VARIANTS`.
"""

from __future__ import annotations

__all__ = ["VARIANT_NAMES"]

#: Every estimator variant, in the order of :data:`needlefuse.cli.evaluation.VARIANTS`.
VARIANT_NAMES: tuple[str, ...] = ("model1", "model2", "model3", "kf", "kf-us", "kf-us-smoothed")
