# paper: the paper's Stage-1 settings on the real KITTI odometry dataset (edit the roots to your
# copy): sequences 00-08 for training, 480x640 input, tau 0.65 and the ResNet-34 trunk (the
# notebook's defaults), 100 epochs, the pure Sampson loss with the spatial mask (no depth term;
# real KITTI has no dataset depth, so the mask is the depth-free Sampson mask unless the root's
# depth is sgbm). Held-out check on sequence 10 (09 is the test sequence of notebook 05).
out_dir: outputs/paper/02_train_matcher
device: cuda
train:
  epochs: 100
  batch_size: 8
  lr: 0.0001
  ckpt_out: outputs/paper/02_train_matcher/matcher.pt
  max_steps_per_epoch: null
task:
  roots:
    - {layout: kitti, root: /data/kitti, seqs: ["00", "01", "02", "03", "04", "05", "06", "07", "08"],
       depth: auto}
  val_fraction: 0.12
  max_val_pairs: 500
  # If notebook 02 prints "WARNING: Stage-1 collapse" (matches pulled towards zero flow, no
  # translation), the pure Sampson loss has no depth to tell true matches apart: give the root
  # depth: sgbm and depth_cache: outputs/paper/cache/sgbm, and the loss supervised_weight: 1.0
  # (the depth-supervised matching term), then check the warning again.
  precise_bn_pairs: 200
  model:
    # of the 20 x 20 = 400 tokens: K below the token count, so the TopK of the paper selects
    # (the paper gives no K)
    top_k: 200
    dustbin: false
  loss:
    # the paper's pure Sampson loss (no Huber robustifier) with its spatial mask
    robust: none
    supervised_weight: 0.0
eval_root: /data/kitti
eval_pairs: 100
