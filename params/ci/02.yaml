# ci: tiny and fast (CI and tests), on the ci rendering of notebook 01 (params/ci/01.yaml).
# The default pipeline at network input 96x320 (4 x 10 tokens), 2 epochs of 4 steps.
out_dir: outputs/ci/02_train_matcher
epochs: 2
batch_size: 2
lr: 0.001
train_root: outputs/ci/data/kitti
train_layout: kitti
depth_cache: outputs/ci/cache/sgbm
max_baseline: 2
max_val_pairs: 4
precise_bn_pairs: 4
image_height: 96
image_width: 320
sinkhorn_iters: 20
top_k: 100
supervised_weight: 1.0
ckpt_out: outputs/ci/02_train_matcher/matcher.pt
max_steps_per_epoch: 4
eval_root: outputs/ci/data/kitti
eval_layout: kitti
eval_seq: "10"
eval_pairs: 3
# no dustbin here: 8 training steps leave a dustbin model with almost no match above tau
dustbin: false
max_depth_m: 100.0
