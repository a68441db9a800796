"""Old import path of :mod:`epidiff.estimators.learned` (the learned estimators); importing it registers them.

``epidiff.estimators_learned.dfm_estimator``, ``.dsac_estimator`` and ``.graph_diff_svd`` are the
modules of :mod:`epidiff.estimators.learned`.
"""

import sys

from epidiff.estimators.learned import GraphDiffSVDEstimator, GraphDiffSVDEstimatorConfig
from epidiff.estimators.learned import dfm_estimator, dsac_estimator, graph_diff_svd

for _mod in (dfm_estimator, dsac_estimator, graph_diff_svd):
    sys.modules[f"{__name__}.{_mod.__name__.rsplit('.', 1)[1]}"] = _mod

__all__ = ["GraphDiffSVDEstimator", "GraphDiffSVDEstimatorConfig"]
