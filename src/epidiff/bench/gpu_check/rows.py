"""Every Table I row and reference row evaluated on the rendered evaluation sequence, timed per pair."""

from __future__ import annotations

import time
from typing import Any

from .settings import EVAL_SEQ

__all__ = ["evaluate_rows"]


def evaluate_rows(data: dict, ckpts: dict[str, str], device: str, s05: dict) -> dict[str, Any]:
    """Every Table I row and reference row on the rendered sequence 09 (exact depth)."""
    from ...config import from_dict
    from ...data.depth import DepthProvider
    from ...data.kitti import load_kitti_sequence
    from ...eval.parts import Parts, PartsConfig
    from ...eval.pipeline import EvalConfig, evaluate_sequence
    from ...eval.report import resolve_methods
    from ...eval.results import SUMMARY

    rows, missing = resolve_methods("all", "I")
    seq = load_kitti_sequence(data["root"], EVAL_SEQ, depth=True)
    depth = DepthProvider(seq, "dataset")
    parts = Parts(PartsConfig(device=device, checkpoints=ckpts))
    cfg = from_dict(EvalConfig, {"scale": s05["scale"], "stride": int(s05["stride"]), "repeats": 1, "progress": True})
    n_pairs = len(range(0, len(seq) - cfg.stride, cfg.stride))
    out: dict[str, Any] = {}
    t0 = time.perf_counter()
    try:
        results = {
            r.spec.name: r
            for r in evaluate_sequence(seq, rows, parts.matcher, parts.refiner, parts.estimator, depth, cfg)
        }
        errors: dict[str, str] = {}
    except Exception as exc:  # noqa: BLE001 - find the failing rows: each row alone
        results, errors = {}, {}
        for row in rows:
            try:
                results[row] = evaluate_sequence(seq, [row], parts.matcher, parts.refiner, parts.estimator, depth, cfg)[
                    0
                ]
            except Exception as e:  # noqa: BLE001 - recorded per row
                errors[row] = f"{type(e).__name__}: {e}"
        if not errors:
            errors = {"(all rows together)": f"{type(exc).__name__}: {exc}"}
    wall = time.perf_counter() - t0
    for row in rows:
        r = results.get(row)
        if r is None:
            out[row] = {"seconds_per_pair": None, "pairs": n_pairs, "failures": n_pairs, "error": errors.get(row)}
            continue
        m = r.row
        out[row] = {
            "seconds_per_pair": r.seconds / max(len(r.pairs), 1),
            "pairs": len(r.pairs),
            "failures": m.failures,
            "error": None,
            **m.subset(SUMMARY),
        }
    return {
        "sequence": EVAL_SEQ,
        "frames": len(seq),
        "pairs": n_pairs,
        "scale": cfg.scale,
        "stride": cfg.stride,
        "wall_s": wall,
        "rows": out,
        "not_implemented": missing,
        "errors": errors,
    }
