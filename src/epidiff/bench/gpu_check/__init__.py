"""GPU check: the paper path end to end on one device, with the time of one paper epoch per stage.

``python -m epidiff.bench.gpu_check --device cuda [--out DIR] [--steps 300] [--frames 100]``

1. Renders, with the suite's renderer, a small KITTI-layout dataset into ``OUT/data/kitti``:
   ``--train-seqs`` training sequences (00, 01, ...) of ``--train-frames`` frames and the
   evaluation sequence 09 of ``--frames`` frames, all at ``--image-hw`` with exact depth.
   Finished sequences with the same configuration are reused.
2. Trains the five stages for ``--steps`` optimisation steps each: Stage 1 ``"matcher"`` with
   the settings of notebook 02 under the paper profile (``params/paper/02.yaml``), Stage 2
   ``"ddpm"`` (03), Stage 3 ``"graph"``, ``"dsac"``, ``"dfm"`` (04). Every setting is read from
   the paper profile, and what it does not set from the notebook's parameters cell: each task is
   built from the profile's ``task:`` mapping and its TrainConfig from ``train:``, as the notebook
   builds them; the check changes only what the rendered data and the step budget need (roots,
   the number of matched pairs, validation caps, epochs, checkpoint paths, the device; AMP on
   CUDA). Those changes are listed per stage in ``results.json`` (``overrides``: ``device``, and
   the changed keys of ``train`` and ``task`` at their place there). Steps: ``E`` epochs of ``S``
   steps with ``E * S = --steps`` and ``S`` at most the steps of a full pass over the check's data.
   Recorded per stage: training pairs/s (the trainer's ``samples_per_s``, whole epochs), the
   steady pairs/s and seconds per step (wall clock between consecutive steps, first
   ``WARMUP_STEPS`` steps left out; on CUDA the device is synchronised at each step so that the
   clock sees finished work), peak GPU memory (``torch.cuda.max_memory_allocated``, reset per
   stage; ``null`` on CPU) and the process peak RSS, and the total loss of every step
   (``OUT/plots/loss_<stage>.png`` and ``results.json``).
3. Evaluates every Table I row and the reference rows (notebook 05's ``methods="all"``) on the
   rendered sequence 09 with the fresh checkpoints, on the same device: seconds per pair (the
   row's matching, refinement and estimation time as if it ran alone) and failures.
4. Projects one paper epoch per stage: training pairs of KITTI 00-08 (the public sequence
   lengths, :data:`KITTI_TRAIN_FRAMES`, through the same pair index, split and caps as the
   tasks) divided by the steady pairs/s; plus validation: the paper's validation pairs times the
   measured seconds per validation pair (second batch of each validation on), and the measured
   rest of an epoch's end (precise BatchNorm, checkpoints; independent of the validation size);
   and the hours of the paper's epochs (the profile's ``train.epochs``; DSAC and DFM:
   ``epochs_dsac`` and ``epochs_dfm``).

Writes ``OUT/results.json`` and ``OUT/REPORT.md``. Nothing is hard-coded about timings: every
number is measured in the run. ``--quick`` shrinks sizes for a CPU wiring run.
"""

from .cli import DEFAULTS, QUICK, UsageError, main
from .projection import KITTI_TRAIN_FRAMES, paper_epoch_pairs, project
from .run import run_check
from .settings import EVAL_SEQ, STAGES, WARMUP_STEPS, notebook_parameters, setting, stage_settings, steps_plan

__all__ = [
    "KITTI_TRAIN_FRAMES",
    "STAGES",
    "main",
    "notebook_parameters",
    "paper_epoch_pairs",
    "run_check",
    "setting",
    "stage_settings",
    "DEFAULTS",
    "EVAL_SEQ",
    "QUICK",
    "UsageError",
    "WARMUP_STEPS",
    "project",
    "steps_plan",
]
