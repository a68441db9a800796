# ci: what differs from params/default/03.yaml (sizes, the ci rendering and checkpoints);
# `python -m epidiff.params show ci 03` prints every parameter.
out_dir: outputs/ci/03_train_ddpm
train:
  epochs: 2
  batch_size: 4
  ckpt_out: outputs/ci/03_train_ddpm/ddpm.pt
  max_steps_per_epoch: 4
task:
  root: outputs/ci/data
  matcher: SIFT
  matcher_ckpt: null  # SIFT has no checkpoint
  max_baseline: 2
  max_pairs: 24
  match_cache: outputs/ci/cache/matches
  model:
    num_steps: 20
    d_model: 32
    n_layers: 2
    # the configuration default (default sets 2)
    refine_samples: 8
eval_root: outputs/ci/data/kitti
eval_pairs: 3
other_matchers: SIFT
