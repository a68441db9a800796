"""Learned relative-pose estimators (the paper's Sec. III); importing this package registers them in
:data:`epidiff.estimators.ESTIMATORS`.

- ``"GraphDiffSVD"``: :mod:`epidiff.estimators.learned.graph_diff_svd` (Stage 3 checkpoint).
- ``"DSAC"``: :mod:`epidiff.estimators.learned.dsac_estimator` (Brachmann et al. 2017).
- ``"DFM"``: :mod:`epidiff.estimators.learned.dfm_estimator` (Deep Fundamental Matrix, Ranftl & Koltun 2018).
- :mod:`epidiff.estimators.learned.baseline`: what DSAC and DFM share.

Layering: above ``models`` (networks are rebuilt with :func:`epidiff.models.load_model`) and above
:mod:`epidiff.estimators.base`, below ``eval``; nothing here imports ``train``.
"""

from . import dfm_estimator  # noqa: F401  registers "DFM"
from . import dsac_estimator  # noqa: F401  registers "DSAC"
from .graph_diff_svd import GraphDiffSVDEstimator, GraphDiffSVDEstimatorConfig

__all__ = ["GraphDiffSVDEstimator", "GraphDiffSVDEstimatorConfig"]
