# paper: the paper's Stage-1 settings on the real KITTI odometry dataset (edit the roots to your
# copy): sequences 00-08 for training, 480x640 input, tau 0.65, 100 epochs, the pure Sampson
# loss with the spatial mask (no depth term; real KITTI has no dataset depth, so the mask is the
# depth-free Sampson mask unless the root's depth is sgbm). Held-out check on sequence 10 (09 is
# the test sequence of notebook 05).
out_dir: outputs/paper/02_train_matcher
device: cuda
train:
  epochs: 100
  batch_size: 8
  lr: 0.0001
  weight_decay: 0.0
  grad_clip: 1.0
  num_workers: 0
  ckpt_out: outputs/paper/02_train_matcher/matcher.pt
  resume: false
  max_steps_per_epoch: null
  log_every: 1
task:
  roots:
    - {layout: kitti, root: /data/kitti, seqs: ["00", "01", "02", "03", "04", "05", "06", "07", "08"],
       depth: auto}
  image_hw: [480, 640]
  max_baseline: 3
  val_fraction: 0.12
  max_pairs: null
  max_val_pairs: 500
  # If notebook 02 prints "WARNING: Stage-1 collapse" (matches pulled towards zero flow, no
  # translation), the pure Sampson loss has no depth to tell true matches apart: give the root
  # depth: sgbm and depth_cache: outputs/paper/cache/sgbm, and the loss supervised_weight: 1.0
  # (the depth-supervised matching term), then check the warning again.
  precise_bn_pairs: 200
  resnet_weights: null
  model:
    tau: 0.65
    # of the 20 x 20 = 400 tokens: K below the token count, so the TopK of the paper selects
    # (the paper gives no K)
    top_k: 200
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
eval_root: /data/kitti
eval_layout: kitti
eval_seq: "10"
eval_pairs: 100
