"""Learned relative-pose estimators (the paper's Sec. III); importing this package registers them in
:data:`epidiff.estimators.ESTIMATORS`.

- ``"GraphDiffSVD"``: :mod:`epidiff.estimators_learned.graph_diff_svd` (Stage 3 checkpoint).
- ``"DSAC"``: :mod:`epidiff.estimators_learned.dsac_estimator` (Brachmann et al. 2017).
- ``"DFM"``: :mod:`epidiff.estimators_learned.dfm_estimator` (Deep Fundamental Matrix, Ranftl & Koltun 2018).

Layering: above ``models`` (networks are rebuilt with :func:`epidiff.models.load_model`), below
``eval``; nothing here imports ``train``.
"""

from . import dfm_estimator  # noqa: F401  registers "DFM"
from . import dsac_estimator  # noqa: F401  registers "DSAC"
from .graph_diff_svd import GraphDiffSVDEstimator, GraphDiffSVDEstimatorConfig

__all__ = ["GraphDiffSVDEstimator", "GraphDiffSVDEstimatorConfig"]
