"""Evaluate table rows on one stereo sequence (the paper's Sec. III).

Every row is matcher -> optional refiner -> estimator. Correspondences of a matcher are computed
once per pair and shared by every row that uses that matcher (and refiner), so adding an
estimator row costs only the estimator.

Per pair (i, j = i + stride) a row records RRE, RTE (of the point transform ``X_j = R X_i + t``,
docs/CONVENTIONS.md), the Sampson distance of the correspondences
it used (its inliers) under its own F and under the ground-truth F, and its status. A row that
fails on a pair counts a failure; that pair is left out of the relative metrics and the
trajectory repeats the previous relative motion there (constant velocity; identity at the start),
so a failure is visible in ``failures`` and in ATE, never silently replaced by another estimator.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from tqdm.auto import tqdm

from ..data.types import StereoSequence
from ..errors import ConfigError
from ..geometry.epipolar import fundamental_from_essential, fundamental_from_motion, sampson_distance
from ..geometry.se3 import invert_T, make_T, point_transform
from ..geometry.stereo import lift_keypoints
from ..data.poses import write_kitti_poses, write_tum_poses
from ..matchers.base import Correspondences
from ..matchers.frames import frame_describer
from ..timing import section
from . import metrics
from .kitti_odometry import kitti_relative_metrics
from .methods import MethodSpec, parse_method
from .results import APE, APE_R, ATE, R_REL, RRE, RTE, SAMPSON, SAMPSON_GT, SAMPSON_INLIERS, T_REL, Metric, ResultRow


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation protocol."""

    stride: int = 1  #: frame gap of a pair (j = i + stride)
    scale: str = "stereo"  #: "stereo" (depth-lifted points, every row alike) or "oracle" (GT norm)
    min_depth_m: float = 0.5  #: lifted points nearer than this are ignored for the stereo scale
    max_depth_m: float = 80.0  #: and farther than this
    progress: bool = True  #: tqdm progress bars
    #: runs per pair of every estimator that is not deterministic (``deterministic = False``:
    #: pymagsac's MAGSAC, which cannot be seeded); the table keeps run 0,
    #: :attr:`RowResult.reruns` holds the others (:func:`rerun_results`)
    repeats: int = 1

    def __post_init__(self) -> None:
        for name in ("stride", "repeats"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"{name}: expected an integer >= 1, got {v!r}")


@dataclass
class PairRecord:
    """One row on one pair."""

    i: int
    j: int
    ok: bool
    status: str
    n_corr: int
    n_used: int
    rre_deg: float = float("nan")
    rte_m: float = float("nan")
    sampson_px2: float = float("nan")  #: mean over all the correspondences, the estimated F
    sampson_inliers_px2: float = float("nan")  #: mean over the estimator's inliers, the estimated F
    sampson_gt_px2: float = float("nan")  #: mean over the estimator's inliers, the ground-truth F
    scale: float = float("nan")
    T_i_j: np.ndarray | None = None  #: estimated relative pose (camera j in camera i), scaled


#: The metrics of a row that are means over its solved pairs: metric -> :class:`PairRecord` attribute.
PAIR_METRICS: dict[Metric, str] = {
    RRE: "rre_deg",
    RTE: "rte_m",
    SAMPSON: "sampson_px2",
    SAMPSON_INLIERS: "sampson_inliers_px2",
    SAMPSON_GT: "sampson_gt_px2",
}


@dataclass
class RowResult:
    """A row over the whole sequence."""

    spec: MethodSpec
    pairs: list[PairRecord] = field(default_factory=list)
    T_w_c: np.ndarray | None = None  #: accumulated trajectory (N, 4, 4), starts at identity
    seconds: float = 0.0  #: matching (+ refinement) and estimation time, as if the row ran alone
    row: ResultRow | None = None  #: the metrics.json table row, set by :func:`evaluate_sequence`
    #: runs 1 .. repeats - 1 of a non-deterministic estimator, each over every pair (else empty)
    reruns: list[list[PairRecord]] = field(default_factory=list)

    def summarise(self, T_gt: np.ndarray) -> ResultRow:
        """The metrics.json table row (docs/CONVENTIONS.md); ``T_gt`` starts at identity."""
        ok = [p for p in self.pairs if p.ok]

        def mean(attr: str) -> float:
            vals = np.array([getattr(p, attr) for p in ok], float)
            vals = vals[np.isfinite(vals)]
            return float(vals.mean()) if len(vals) else float("nan")

        absm = metrics.absolute_metrics(T_gt, self.T_w_c)
        kitti = kitti_relative_metrics(T_gt, self.T_w_c)  # None where the path is shorter than 100 m
        values = {m.key: mean(attr) for m, attr in PAIR_METRICS.items()}
        values |= {m.key: absm[m.key] for m in (ATE, APE, APE_R)}
        values |= {m.key: kitti[m.key] for m in (T_REL, R_REL)}
        return ResultRow(self.spec.name, len(self.pairs), len(self.pairs) - len(ok), values, self.seconds)


PartFactory = Callable[[str], object]


def evaluate_sequence(
    seq: StereoSequence,
    methods: Sequence[str],
    build_matcher: PartFactory,
    build_refiner: PartFactory,
    build_estimator: PartFactory,
    depth: Callable[[int], np.ndarray] | None,
    cfg: EvalConfig = EvalConfig(),
) -> list[RowResult]:
    """Run every row of ``methods`` over the consecutive pairs of ``seq``.

    Args:
        seq: the (already subset) sequence with ground-truth poses.
        methods: row labels (see :mod:`epidiff.eval.methods`).
        build_matcher / build_refiner / build_estimator: ``name -> part`` factories; a part that
            cannot be built raises ConfigError naming what makes it (e.g. a training notebook).
        depth: ``i -> (H, W)`` depth of frame i in metres (needed for ``scale="stereo"`` and by
            learned estimators that lift points).
        cfg: protocol.

    Returns:
        One :class:`RowResult` per row, in the order of ``methods``.
    """
    if seq.T_w_c is None:
        raise ConfigError(f"{seq.root}: evaluation needs ground-truth poses and this sequence has none")
    if cfg.scale not in ("stereo", "oracle"):
        raise ConfigError(f"scale: expected 'stereo' or 'oracle', got {cfg.scale!r}")
    if cfg.scale == "stereo" and depth is None:
        raise ConfigError("scale='stereo' needs a depth provider")
    pairs = [(i, i + cfg.stride) for i in range(0, len(seq) - cfg.stride, cfg.stride)]
    if not pairs:
        raise ConfigError(
            f"stride: {cfg.stride} leaves no pair in the {len(seq)} frame(s) of {seq.name!r}; "
            f"a pair needs stride + 1 = {cfg.stride + 1} frames"
        )
    specs = [parse_method(m) for m in methods]
    if len({s.name for s in specs}) != len(specs):
        raise ConfigError(f"methods: duplicate rows in {list(methods)}")
    # Build every part first, so a missing checkpoint stops the run before any work.
    # Each part once, however many rows share it.
    matchers = {name: build_matcher(name) for name in dict.fromkeys(s.matcher for s in specs)}
    refiners = {name: build_refiner(name) for name in dict.fromkeys(s.refiner for s in specs if s.refiner)}
    estimators = {name: build_estimator(name) for name in dict.fromkeys(s.estimator for s in specs)}
    results = [RowResult(s) for s in specs]
    for res in results:
        if not getattr(estimators[res.spec.estimator], "deterministic", True):
            res.reruns = [[] for _ in range(cfg.repeats - 1)]
    # depth of frame i is needed only for the stereo scale and by estimators that lift points;
    # otherwise (oracle scale, classical rows) no SGBM runs at all
    needs_depth = depth is not None and (
        cfg.scale == "stereo" or any(getattr(e, "uses_depth", False) for e in estimators.values())
    )

    K = np.ascontiguousarray(seq.K, dtype=np.float64)
    frames = [0] + [j for _, j in pairs]
    T_gt = seq.T_w_c[frames]
    images: dict[int, np.ndarray] = {}
    features: dict[tuple[str, int], object] = {}  # (matcher, frame) -> features, reused by the next pair
    for i, j in tqdm(pairs, desc=f"{seq.name}: pairs", disable=not cfg.progress):
        for k in (i, j):
            if k not in images:
                images[k] = seq.load_left(k)
        for cache in (images, features):
            for key in [key for key in cache if (key[1] if isinstance(key, tuple) else key) < i]:
                del cache[key]
        T_i_j_gt = seq.T_i_j(i, j)
        F_gt = fundamental_from_motion(T_i_j_gt, K)
        with section("stereo scale"):
            depth_i = depth(i) if needs_depth else None
        # (matcher, refiner) -> (correspondences, seconds it took including the matching)
        corr_cache: dict[tuple[str, str | None], tuple[Correspondences, float]] = {}
        for res in results:
            s = res.spec
            if (s.matcher, None) not in corr_cache:
                t0 = time.perf_counter()
                corr = _match(matchers[s.matcher], s.matcher, images, features, i, j)
                corr_cache[(s.matcher, None)] = (corr, time.perf_counter() - t0)
            if (s.matcher, s.refiner) not in corr_cache:
                base, t_base = corr_cache[(s.matcher, None)]
                t0 = time.perf_counter()
                corr = refiners[s.refiner].refine(images[i], images[j], base, K)
                corr_cache[(s.matcher, s.refiner)] = (corr, t_base + time.perf_counter() - t0)
            corr, t_corr = corr_cache[(s.matcher, s.refiner)]
            t0 = time.perf_counter()
            res.pairs.append(_estimate_pair(estimators[s.estimator], corr, K, i, j, T_i_j_gt, F_gt, depth_i, cfg))
            res.seconds += t_corr + time.perf_counter() - t0
            for run in res.reruns:  # same correspondences, another draw of the estimator (not timed)
                run.append(_estimate_pair(estimators[s.estimator], corr, K, i, j, T_i_j_gt, F_gt, depth_i, cfg))
    T_gt_rel = gt_relative(T_gt)
    for res in results:
        _finish(res, T_gt_rel)
    return results


def _finish(res: RowResult, T_gt_rel: np.ndarray) -> RowResult:
    res.T_w_c = metrics.accumulate_trajectory(_relative_poses(res.pairs))
    res.row = res.summarise(T_gt_rel)
    return res


def n_runs(results: Sequence[RowResult]) -> int:
    """Runs the rows of one :func:`evaluate_sequence` call hold (1 when nothing was repeated)."""
    return 1 + max((len(r.reruns) for r in results), default=0)


def rerun_results(results: Sequence[RowResult], run: int, T_gt: np.ndarray) -> list[RowResult]:
    """The rows as run ``run`` (0 .. :func:`n_runs` - 1) saw them: each repeated row replaced by a
    row over its ``run``-th draw (trajectory and summary computed from it), the others unchanged.

    Args:
        results: the rows of one :func:`evaluate_sequence` call.
        run: 0 returns ``results`` as they are.
        T_gt: ``(N, 4, 4)`` ground-truth poses of the evaluated frames (any origin).
    """
    if not 0 <= run < n_runs(results):
        raise ValueError(f"rerun_results: run {run} outside 0 .. {n_runs(results) - 1}")
    if run == 0:
        return list(results)
    gt = gt_relative(np.asarray(T_gt, np.float64))
    return [_finish(RowResult(r.spec, r.reruns[run - 1], seconds=float("nan")), gt) if r.reruns else r for r in results]


def _match(matcher, name: str, images: dict, features: dict, i: int, j: int) -> Correspondences:
    """Match frames i and j, reusing frame features when the matcher can split the two steps.

    A matcher exposing ``detect(img)`` (or ``extract(img)``) and ``match_features(f0, f1)``
    computes each frame's features once per sequence (:func:`epidiff.matchers.frames.frame_describer`,
    image by image); otherwise ``match(img0, img1)`` is called.
    """
    describe = frame_describer(matcher, batched=False)
    if describe is None:
        with section("matching"):
            return matcher.match(images[i], images[j])
    for k in (i, j):
        if (name, k) not in features:
            with section("features"):
                (features[(name, k)],) = describe([images[k]])
    with section("matching"):  # the fine stage of a learned matcher included
        return matcher.match_features(features[(name, i)], features[(name, j)])


def _estimate_pair(
    estimator,
    corr: Correspondences,
    K: np.ndarray,
    i: int,
    j: int,
    T_i_j_gt: np.ndarray,
    F_gt: np.ndarray,
    depth_i: np.ndarray | None,
    cfg: EvalConfig,
) -> PairRecord:
    n = len(corr)
    # learned estimators that lift correspondences (GraphDiffSVD) get frame i's depth
    kw = {"depth0": depth_i} if getattr(estimator, "uses_depth", False) else {}
    with section("estimator"):
        out = estimator.estimate(corr.x0, corr.x1, K, **kw)
    if not out.ok:
        return PairRecord(i, j, False, out.status, n, 0)
    used = np.asarray(out.inliers, bool)
    R_gt, t_gt = point_transform(T_i_j_gt)
    if cfg.scale == "oracle":
        scale = float(np.linalg.norm(T_i_j_gt[:3, 3]))
    else:
        with section("stereo scale"):
            P0, valid = lift_keypoints(corr.x0, depth_i, K)
            z = P0[:, 2]
            sel = used & valid & (z > cfg.min_depth_m) & (z < cfg.max_depth_m)
            scale, _ = metrics.stereo_scale(P0[sel], corr.x1[sel], K, out.R, out.t)
        if not np.isfinite(scale) or scale <= 0:
            return PairRecord(i, j, False, "stereo scale: too few consistent lifted inliers", n, int(used.sum()))
    t_est = scale * np.asarray(out.t, float).reshape(3) / np.linalg.norm(out.t)
    T_i_j = invert_T(make_T(out.R, t_est))
    F_est = fundamental_from_essential(out.E, K)
    x0, x1 = corr.x0[used], corr.x1[used]
    return PairRecord(
        i,
        j,
        True,
        out.status,
        n,
        int(used.sum()),
        rre_deg=float(metrics.rre_deg(out.R, R_gt)),
        rte_m=float(metrics.rte_m(t_est, t_gt)),
        sampson_px2=float(np.mean(sampson_distance(corr.x0, corr.x1, F_est))) if n else float("nan"),
        sampson_inliers_px2=float(np.mean(sampson_distance(x0, x1, F_est))) if len(x0) else float("nan"),
        sampson_gt_px2=float(np.mean(sampson_distance(x0, x1, F_gt))) if len(x0) else float("nan"),
        scale=scale,
        T_i_j=T_i_j,
    )


def _relative_poses(pairs: Sequence[PairRecord]) -> np.ndarray:
    """Per-pair relative poses; a failed pair repeats the previous motion (identity first)."""
    prev = np.eye(4)
    out = []
    for p in pairs:
        if p.ok and p.T_i_j is not None:
            prev = p.T_i_j
        out.append(prev)
    return np.stack(out) if out else np.zeros((0, 4, 4))


def write_trajectories(
    results: Sequence[RowResult], T_gt: np.ndarray, times: np.ndarray, out_dir: str | Path
) -> dict[str, Path]:
    """``gt.kitti.txt`` and ``<slug>.kitti.txt`` / ``.tum.txt`` per row (evo-readable).

    Poses are relative to the first evaluated frame, as the estimated trajectories are.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gt = gt_relative(T_gt)
    paths = {"gt": out / "gt.kitti.txt"}
    write_kitti_poses(paths["gt"], gt)
    write_tum_poses(out / "gt.tum.txt", times, gt)
    for r in results:
        p = out / f"{r.spec.slug}.kitti.txt"
        write_kitti_poses(p, r.T_w_c)
        write_tum_poses(out / f"{r.spec.slug}.tum.txt", times, r.T_w_c)
        paths[r.spec.name] = p
    return paths


def per_pair_table(results: Sequence[RowResult]) -> list[dict]:
    """Flat per-pair records of every row (for metrics.json and the per-frame plot)."""
    rows = []
    for r in results:
        for p in r.pairs:
            rows.append(
                {
                    "method": r.spec.name,
                    "i": p.i,
                    "j": p.j,
                    "ok": p.ok,
                    "status": p.status,
                    "n_corr": p.n_corr,
                    "n_used": p.n_used,
                    **{m.key: getattr(p, attr) for m, attr in PAIR_METRICS.items()},
                    "scale": p.scale,
                }
            )
    return rows


def table_rows(results: Sequence[RowResult]) -> list[ResultRow]:
    """The metrics.json ``table`` (computed once in :func:`evaluate_sequence`)."""
    return [r.row for r in results]


def gt_relative(T_gt: np.ndarray) -> np.ndarray:
    """Ground-truth trajectory relative to its first pose."""
    return invert_T(T_gt[0]) @ T_gt


__all__ = [
    "EvalConfig",
    "PairRecord",
    "RowResult",
    "evaluate_sequence",
    "write_trajectories",
    "per_pair_table",
    "table_rows",
    "gt_relative",
    "n_runs",
    "rerun_results",
]
