# ci: tiny and fast, on the ci rendering; SIFT correspondences.
out_dir: outputs/ci/04_train_graph_svd
train:
  epochs: 1
  batch_size: 4
  lr: 0.001
  ckpt_out: outputs/ci/04_train_graph_svd/graph.pt
  resume: false
  max_steps_per_epoch: 3
task:
  data: render
  root: outputs/ci/data
  matcher: SIFT
  matcher_ckpt: null  # SIFT has no checkpoint
  refiner_ckpt: outputs/ci/03_train_ddpm/ddpm.pt
  frames: null
  max_baseline: 2
  max_pairs: 16
  match_cache: outputs/ci/cache/matches
  max_corr: 96
  sigma_px: 0.5
  outlier_ratio: 0.2
  depth_cache: outputs/cache/sgbm
  model:
    n_hyp: 5
    k_knn: 8
    d_model: 32
    n_layers: 1
    w_align: 1.0
    w_epi: 1.0
    w_svd: 1.0
epochs_dsac: 1
epochs_dfm: 1
dfm_model: {bce_weight: 0.3, polish_irls_steps: 20, polish_lm_evals: 20}
dsac_ckpt_out: outputs/ci/04_train_graph_svd/dsac.pt
dfm_ckpt_out: outputs/ci/04_train_graph_svd/dfm.pt
eval_root: outputs/ci/data/kitti
eval_frames: 4
