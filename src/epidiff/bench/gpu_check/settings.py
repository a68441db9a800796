"""The check's stages and constants, the notebooks' parameters under a profile, and the steps plan.

The training notebooks 02-04 take two mappings beside their own keys (``out_dir``, ``device``,
``seed``, ``eval_*``, ...): ``train`` (the :class:`~epidiff.train.TrainConfig` fields) and
``task`` (the task's parameters, with nested ``model`` / ``loss`` / ``roots`` where the task has
them), the ``train:`` and ``task:`` of ``python -m epidiff.train <task> --params p.yaml``.
:func:`stage_settings` gives what a notebook gets under a profile (:func:`epidiff.params.resolve`);
:func:`setting` reads one value by its dotted path (``"train.epochs"``).
"""

from __future__ import annotations

import ast
import json
import math
from typing import Any

__all__ = ["STAGES", "EVAL_SEQ", "WARMUP_STEPS", "notebook_parameters", "setting", "stage_settings", "steps_plan"]


#: stage -> (notebook / profile number, dotted path of the paper-epochs value in that profile file).
STAGES: dict[str, tuple[str, str]] = {
    "matcher": ("02", "train.epochs"),
    "ddpm": ("03", "train.epochs"),
    "graph": ("04", "train.epochs"),
    "dsac": ("04", "epochs_dsac"),
    "dfm": ("04", "epochs_dfm"),
}
EVAL_SEQ = "09"
#: Training steps of each stage's first epoch left out of the steady rate.
WARMUP_STEPS = 5


def notebook_parameters(number: str) -> dict[str, Any]:
    """The ``name = value`` lines of the parameters cell of ``notebooks/<number>_*.ipynb``."""
    from ...paths import repo_root

    found = sorted((repo_root() / "notebooks").glob(f"{number}_*.ipynb"))
    if len(found) != 1:
        raise FileNotFoundError(f"notebooks/{number}_*.ipynb: expected one notebook, found {len(found)}")
    nb = json.loads(found[0].read_text())
    cells = [c for c in nb["cells"] if "parameters" in c.get("metadata", {}).get("tags", [])]
    if len(cells) != 1:
        raise ValueError(f"{found[0]}: expected one cell tagged 'parameters', found {len(cells)}")
    src = cells[0]["source"]
    out: dict[str, Any] = {}
    for node in ast.parse(src if isinstance(src, str) else "".join(src)).body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            out[node.targets[0].id] = ast.literal_eval(node.value)
    return out


def stage_settings(number: str, profile: str = "paper") -> dict[str, Any]:
    """Notebook ``number``'s parameters under ``profile`` (:func:`epidiff.params.resolve`: the
    profile chain merged into the parameters cell, as the notebook merges it)."""
    from ...params import resolve

    return resolve(profile, number, defaults=True)


def setting(s: dict[str, Any], path: str) -> Any:
    """The value at dotted ``path`` of settings ``s`` (``"train.epochs"``, ``"epochs_dfm"``)."""
    node: Any = s
    for name in path.split("."):
        node = node[name]
    return node


def steps_plan(steps: int, full_pass: int) -> tuple[int, int]:
    """``(epochs, steps_per_epoch)``: the fewest epochs E with E * S = steps and S <= full_pass."""
    for e in range(max(1, math.ceil(steps / max(full_pass, 1))), steps + 1):
        if steps % e == 0 and steps // e <= full_pass:
            return e, steps // e
    return steps, 1
