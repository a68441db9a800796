# paper-mini: params/paper/02.yaml on the real excerpts (sizes, roots, device changed).
out_dir: outputs/paper-mini/02_train_matcher
device: cpu
train:
  epochs: 1
  batch_size: 2
  lr: 0.0001
  weight_decay: 0.0
  grad_clip: 1.0
  num_workers: 0
  ckpt_out: outputs/paper-mini/02_train_matcher/matcher.pt
  resume: false
  max_steps_per_epoch: 2
  log_every: 1
task:
  roots:
    - {layout: kitti, root: ../shared/data/kitti_odometry_mini, seqs: ["06"], frames: [0, 31],
       depth: auto}
  image_hw: [240, 320]
  max_baseline: 3
  val_fraction: 0.12
  max_pairs: null
  max_val_pairs: 2
  precise_bn_pairs: 2
  resnet_weights: null
  model:
    tau: 0.65
    # half of the 10 x 10 tokens at 240x320, the ratio of the paper profile (200 of 400)
    top_k: 50
    # Sinkhorn to a relative marginal tolerance (doubly stochastic P), capped
    sinkhorn_iters: 3000
    sinkhorn_tol: 0.001
    dustbin: false
    trunk: resnet34
  loss:
    # the paper's pure Sampson loss (no Huber robustifier) with its spatial mask
    robust: none
    mask_mode: auto
    supervised_weight: 0.0
    max_depth_m: 100.0
eval_root: ../shared/data/kitti_odometry_mini
eval_layout: kitti
eval_seq: "06"
eval_pairs: 2
eval_first_frame: 31
