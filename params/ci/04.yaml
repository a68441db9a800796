# ci: what differs from params/default/04.yaml (sizes, the ci rendering and checkpoints);
# `python -m epidiff.params show ci 04` prints every parameter.
out_dir: outputs/ci/04_train_graph_svd
train:
  epochs: 1
  batch_size: 4
  ckpt_out: outputs/ci/04_train_graph_svd/graph.pt
  max_steps_per_epoch: 3
task:
  root: outputs/ci/data
  matcher: SIFT
  matcher_ckpt: null  # SIFT has no checkpoint
  refiner_ckpt: outputs/ci/03_train_ddpm/ddpm.pt
  max_baseline: 2
  max_pairs: 16
  match_cache: outputs/ci/cache/matches
  max_corr: 96
  model:
    d_model: 32
    n_layers: 1
    # the configuration default (default sets 5)
    pose_irls_steps: 0
epochs_dsac: 1
epochs_dfm: 1
dsac_ckpt_out: outputs/ci/04_train_graph_svd/dsac.pt
dfm_ckpt_out: outputs/ci/04_train_graph_svd/dfm.pt
eval_root: outputs/ci/data/kitti
eval_frames: 4
