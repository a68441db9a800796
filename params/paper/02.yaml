# paper: the paper's Stage-1 settings on the real KITTI odometry dataset (edit the roots to your
# copy): sequences 00-08 for training, 480x640 input, tau 0.65, 100 epochs, the pure Sampson
# loss with the spatial mask (no depth term; real KITTI has no dataset depth, so the mask is the
# depth-free Sampson mask unless train_depth is sgbm). Held-out check on sequence 10 (09 is the
# test sequence of notebook 05).
out_dir: outputs/paper/02_train_matcher
epochs: 100
batch_size: 8
lr: 0.0001
train_root: /data/kitti
train_layout: kitti
train_seqs: "00;01;02;03;04;05;06;07;08"
train_depth: auto
max_baseline: 3
val_fraction: 0.12
max_val_pairs: 500
image_height: 480
image_width: 640
tau: 0.65
top_k: 200  # of the 20 x 20 = 400 tokens: K below the token count, so the TopK of the paper selects (the paper gives no K)
sinkhorn_iters: 50
dustbin: false
mask_mode: auto
supervised_weight: 0.0
# If notebook 02 prints "WARNING: Stage-1 collapse" (matches pulled towards zero flow, no translation),
# the pure Sampson loss has no depth to tell true matches apart: set train_depth: sgbm and
# supervised_weight: 1.0 (the depth-supervised matching term), then check the warning again.
precise_bn_pairs: 200
ckpt_out: outputs/paper/02_train_matcher/matcher.pt
eval_root: /data/kitti
eval_layout: kitti
eval_seq: "10"
eval_pairs: 100
max_depth_m: 100.0
device: cuda
max_steps_per_epoch: 0
