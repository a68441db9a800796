"""The paper's doubly stochastic assignment on the real KITTI excerpt.

The paper's ``P_1 = Sinkhorn(S_1)`` has ``P 1 = 1`` and ``P^T 1 = 1``. On real frames of KITTI 06,
for the paper's configuration (ResNet-34 trunk, 480x640, no dustbin) and the default one (XFeat
trunk, dustbin), untrained and after a few training steps on other frames, every row and column
sum of ``P`` must be within 1e-3 of its marginal (relative; the dustbin row and column have
marginals ``N`` and ``M``). The paper-mini run of every notebook checks its trained checkpoint the
same way (``test_notebooks_real``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from epidiff.config import from_dict
from epidiff.data.kitti import load_kitti_sequence
from epidiff.matchers import make_matcher
from epidiff.models.matcher.transport import marginal_error
from epidiff.train import TrainConfig, train
from epidiff.train.pair_data import root_spec
from epidiff.train.tasks import MatcherTask

TOL = 1e-3
PAPER = dict(image_hw=[480, 640], trunk="resnet34", dustbin=False, tau=0.65, top_k=200)
DEFAULT = dict(image_hw=[480, 640], trunk="xfeat", dustbin=True, tau=0.2, top_k=512, xfeat_keypoints_per_cell=8)
PAIRS = [(40, 41), (45, 47)]  # frames no training step below sees (it trains on 0-20)

pytestmark = pytest.mark.usefixtures("two_threads")


@pytest.fixture(scope="module")
def seq06(kitti_root):
    return load_kitti_sequence(kitti_root, "06")


def _check_doubly_stochastic(matcher, seq) -> None:
    for i, j in PAIRS:
        rep = matcher.transport_report(seq.load_left(i), seq.load_left(j))
        assert rep["sinkhorn_error"] <= TOL, (i, j, rep)
        assert rep["sinkhorn_iterations"] < matcher.model.cfg.sinkhorn_iters, (i, j, rep)
        if not matcher.model.cfg.dustbin:  # real rows and columns sum to 1 exactly as the paper
            for key in ("row_sum_min", "col_sum_min"):
                assert rep[key] >= 1 - TOL, (key, rep)
            for key in ("row_sum_max", "col_sum_max"):
                assert rep[key] <= 1 + TOL, (key, rep)
        assert 0 <= rep["matches_after_top_k"] <= min(rep["matches_before_top_k"], matcher.model.cfg.top_k)


@pytest.mark.parametrize("model", [PAPER, DEFAULT], ids=["paper", "default"])
def test_untrained_assignment_is_doubly_stochastic(seq06, model):
    _check_doubly_stochastic(make_matcher("Sparse Epi Matcher", checkpoint=None, model=model), seq06)


def test_raw_resnet_tokens_do_not_converge_in_the_old_fixed_count(seq06):
    # why token_norm is "sqrt_d": raw ResNet tokens (squared norms ~2,000) leave P far from
    # doubly stochastic after the 50 iterations the suite used to run
    m = make_matcher(
        "Sparse Epi Matcher",
        checkpoint=None,
        model={**PAPER, "token_norm": "none", "sinkhorn_tol": None, "sinkhorn_iters": 50},
    )
    rep = m.transport_report(seq06.load_left(40), seq06.load_left(41))
    assert rep["sinkhorn_error"] > 0.5 and rep["row_sum_max"] > 1.5


@pytest.mark.parametrize("model", [PAPER, DEFAULT], ids=["paper", "default"])
def test_trained_assignment_is_doubly_stochastic(seq06, kitti_root, tmp_path, model):
    params = dict(
        roots=[root_spec("kitti", str(kitti_root), "06", depth="none", frames="0:21")],
        image_hw=[240, 320],
        max_baseline=2,
        val_fraction=0.2,
        max_val_pairs=1,
        precise_bn_pairs=0,
        model={**model, "image_hw": [240, 320]},
        loss=dict(supervised_weight=0.0, mask_mode="sampson"),
    )
    cfg = from_dict(
        TrainConfig, dict(epochs=1, batch_size=1, lr=1e-3, ckpt_out=str(tmp_path / "m.pt"), max_steps_per_epoch=3)
    )
    task = MatcherTask(params)
    before = {k: v.clone() for k, v in task.build_model().state_dict().items()}
    result = train(task, cfg, progress=False)
    after = torch.load(result.best_path, weights_only=True)["model"]
    assert any(not torch.equal(before[k], after[k]) for k in before if before[k].is_floating_point())
    _check_doubly_stochastic(make_matcher("Sparse Epi Matcher", checkpoint=str(result.best_path)), seq06)


def test_marginal_error_is_the_relative_row_and_column_error():
    P = torch.tensor([[[0.5, 0.5], [0.25, 0.8]]], dtype=torch.float64)
    err = marginal_error(P.log(), torch.zeros(1, 2, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64))
    np.testing.assert_allclose(err.numpy(), [0.3])  # column 1 sums to 1.3
