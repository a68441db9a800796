"""The consensus step: a robust epipolar geometry of the matches themselves (OpenCV USAC_MAGSAC) and the step to it.

:func:`consensus_fundamental` fits it (no ground truth: only the matches and the intrinsics);
:func:`consensus_offsets` is the pseudo-ground-truth step (:func:`epidiff.models.ddpm.offset_targets`)
towards it. The DDPM reads it in its condition and prior (:func:`epidiff.models.ddpm.consensus_features`),
the "Consensus" refiner (:mod:`epidiff.refiners.consensus_refiner`) applies it alone.
"""

from __future__ import annotations

import cv2
import numpy as np

from epidiff.errors import ConfigError
from epidiff.geometry.epipolar import fundamental_from_essential, normalize_with_K, sampson_distance
from epidiff.geometry.refine import refine_essential
from epidiff.timing import timed

from .config import CONSENSUS_MODELS, DDPMConfig
from .targets import check_points, offset_targets

__all__ = ["consensus_fundamental", "consensus_offsets"]

#: Default evaluations of the manifold fit that polishes the consensus E on the pixels
#: (``DDPMConfig.consensus_polish_evals``; 0: the USAC estimate as it is).
POLISH_EVALS = DDPMConfig.consensus_polish_evals


def _polish_on_pixels(
    F: np.ndarray, x0: np.ndarray, x1: np.ndarray, K0: np.ndarray, K1: np.ndarray, thr: float, evals: int
):
    """``F`` after at most ``evals`` evaluations of the robust Sampson fit of its E on the pixels
    (:func:`epidiff.geometry.refine.refine_essential`, its inliers, Sampson within ``thr^2``, as
    the residual weights); unchanged with fewer than 8 inliers or ``evals = 0``."""
    inl = (sampson_distance(x0, x1, F) <= thr**2).astype(np.float64)
    if evals == 0 or inl.sum() < 8 or not np.isfinite(F).all():
        return F
    E = refine_essential(K1.T @ F @ K0, x0, x1, K0, inl, 1.0, evals, K1=K1)
    return fundamental_from_essential(E, K0, K1)


@timed("consensus fit")
def consensus_fundamental(
    x0: np.ndarray,
    x1: np.ndarray,
    K0: np.ndarray | None = None,
    K1: np.ndarray | None = None,
    threshold_px: float = 2.0,
    model: str = "E",
    polish_evals: int = POLISH_EVALS,
) -> np.ndarray | None:
    """A robust fundamental matrix of the matches themselves (OpenCV USAC_MAGSAC; no ground truth).

    ``model="E"``: ``findEssentialMat`` on ``K^-1 x`` (threshold ``threshold_px`` over the mean
    focal length), ``F = K1^-T E K0^-1``; of several returned solutions the one with the most
    inliers, then polished on the pixels by at most ``polish_evals`` evaluations of the robust
    Sampson fit on the essential manifold (:func:`epidiff.geometry.refine.refine_essential`, its
    inliers as weights; measured: USAC on the ``K^-1 x`` of an identity camera is less accurate
    than that fit on real KITTI and the rendered sequences; 0: no polish).
    ``model="F"``: ``findFundamentalMat(USAC_MAGSAC, threshold_px)`` on the pixels (never polished).

    Returns:
        ``(3, 3)`` F, or ``None`` when fewer than 8 matches or no estimate.
    """
    x0, x1 = check_points("x0", x0), check_points("x1", x1)
    if model not in CONSENSUS_MODELS:
        raise ConfigError(f"consensus_model: expected one of {CONSENSUS_MODELS}, got {model!r}")
    if isinstance(polish_evals, bool) or not isinstance(polish_evals, int) or polish_evals < 0:
        raise ConfigError(f"consensus polish_evals: expected an integer >= 0, got {polish_evals!r}")
    if len(x0) < 8:
        return None
    try:  # OpenCV's USAC asserts on degenerate sets (e.g. near-zero motion): no estimate
        if model == "F":
            F_est, _ = cv2.findFundamentalMat(
                np.ascontiguousarray(x0), np.ascontiguousarray(x1), cv2.USAC_MAGSAC, float(threshold_px), 0.999, 1000
            )
        else:
            if K0 is None or K1 is None:
                raise ConfigError("consensus_model 'E' needs the intrinsics K0 and K1")
            K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
            f = 0.25 * (K0[0, 0] + K0[1, 1] + K1[0, 0] + K1[1, 1])
            n0, n1 = normalize_with_K(x0, K0), normalize_with_K(x1, K1)
            E, _ = cv2.findEssentialMat(
                np.ascontiguousarray(n0),
                np.ascontiguousarray(n1),
                np.eye(3),
                cv2.USAC_MAGSAC,
                0.999,
                float(threshold_px) / f,
            )
            if E is None or E.ndim != 2 or E.shape[1] != 3 or E.shape[0] % 3 or not len(E):
                return None
            cands = [fundamental_from_essential(e, K0, K1) for e in E.reshape(-1, 3, 3)]
            F_est = max(cands, key=lambda Fc: int((sampson_distance(x0, x1, Fc) <= threshold_px**2).sum()))
            F_est = _polish_on_pixels(F_est, x0, x1, K0, K1, threshold_px, polish_evals)
    except cv2.error:
        return None
    if F_est is None or F_est.shape != (3, 3) or not np.isfinite(F_est).all():
        return None
    return F_est


def consensus_offsets(
    x0: np.ndarray,
    x1: np.ndarray,
    threshold_px: float = 2.0,
    target: str = "half",
    K0: np.ndarray | None = None,
    K1: np.ndarray | None = None,
    model: str = "E",
    polish_evals: int = POLISH_EVALS,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The pseudo-ground-truth step towards :func:`consensus_fundamental` of the matches
    (``polish_evals``: its polish, :func:`consensus_fundamental`).

    Returns:
        ``(offsets (N, 4) px, sampson (N,) px^2)``: :func:`offset_targets` and the Sampson
        distance under the consensus F; ``None`` when fewer than 8 matches or no estimate.
    """
    x0, x1 = check_points("x0", x0), check_points("x1", x1)
    F_est = consensus_fundamental(x0, x1, K0, K1, threshold_px, model, polish_evals)
    if F_est is None:
        return None
    return offset_targets(x0, x1, F_est, target), sampson_distance(x0, x1, F_est)
