"""The check's stages and constants, the notebooks' parameters under a profile, and the steps plan."""

from __future__ import annotations

import ast
import json
import math
from typing import Any

__all__ = ["STAGES", "EVAL_SEQ", "WARMUP_STEPS", "notebook_parameters", "stage_settings", "steps_plan"]


#: stage -> (notebook / profile number, paper-epochs parameter of that profile file).
STAGES: dict[str, tuple[str, str]] = {"matcher": ("02", "epochs"), "ddpm": ("03", "epochs"),
                                      "graph": ("04", "epochs"), "dsac": ("04", "epochs_baselines"),
                                      "dfm": ("04", "epochs_baselines")}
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
    """Notebook ``number``'s parameters under ``params/<profile>/<number>.yaml`` (profile wins)."""
    import yaml

    from ...paths import repo_root

    prof = yaml.safe_load((repo_root() / "params" / profile / f"{number}.yaml").read_text()) or {}
    return {**notebook_parameters(number), **prof}


def steps_plan(steps: int, full_pass: int) -> tuple[int, int]:
    """``(epochs, steps_per_epoch)``: the fewest epochs E with E * S = steps and S <= full_pass."""
    for e in range(max(1, math.ceil(steps / max(full_pass, 1))), steps + 1):
        if steps % e == 0 and steps // e <= full_pass:
            return e, steps // e
    return steps, 1
