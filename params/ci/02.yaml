# ci: tiny and fast (CI and tests), on the ci rendering of notebook 01 (params/ci/01.yaml).
# The default pipeline at network input 96x320 (4 x 10 tokens), 2 epochs of 4 steps.
out_dir: outputs/ci/02_train_matcher
train:
  epochs: 2
  batch_size: 2
  lr: 0.001
  weight_decay: 0.0
  grad_clip: 1.0
  num_workers: 0
  ckpt_out: outputs/ci/02_train_matcher/matcher.pt
  resume: false
  max_steps_per_epoch: 4
  log_every: 1
task:
  roots:
    - {layout: kitti, root: outputs/ci/data/kitti, depth: auto}
  image_hw: [96, 320]
  max_baseline: 2
  val_fraction: 0.2
  max_pairs: null
  max_val_pairs: 4
  precise_bn_pairs: 4
  resnet_weights: null
  model:
    tau: 0.65
    top_k: 100
    # Sinkhorn to a relative marginal tolerance (doubly stochastic P), capped
    sinkhorn_iters: 3000
    sinkhorn_tol: 0.001
    # no dustbin here: 8 training steps leave a dustbin model with almost no match above tau
    dustbin: false
    trunk: resnet34
  loss:
    mask_mode: auto
    supervised_weight: 1.0
    max_depth_m: 100.0
eval_root: outputs/ci/data/kitti
eval_layout: kitti
eval_seq: "10"
eval_pairs: 3
