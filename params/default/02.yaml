# default: the embedded demo (`make reproduce`) on the rendering of notebook 01 (data/rendered):
# KITTI-layout sequences 00-08 (exact depth) for training and validation, held-out evaluation
# on sequence 10. Network input 480x640 as the paper; sized to train in about 35 minutes on a
# 2-core CPU: 12 epochs of 60 steps of 2 pairs (4 epochs left the held-out median true error at
# 5.7 px and 55-76 of 99 Table I pairs failing; 12: 4.0 px and 17-27), with the optional depth-supervised term (the
# paper profile trains the pure Sampson loss). The notebook defaults are this profile.
out_dir: outputs/default/02_train_matcher
epochs: 12
batch_size: 2
lr: 0.001
grad_clip: 1.0
train_root: data/rendered/kitti
train_layout: kitti
train_depth: auto
max_baseline: 3
val_fraction: 0.2
max_val_pairs: 6
precise_bn_pairs: 8
image_height: 480
image_width: 640
tau: 0.65
top_k: 400
sinkhorn_iters: 50
supervised_weight: 1.0
ckpt_out: outputs/default/02_train_matcher/matcher.pt
max_steps_per_epoch: 60
eval_root: data/rendered/kitti
eval_layout: kitti
eval_seq: "10"
eval_pairs: 10
eval_baseline: 1
dustbin: true
max_depth_m: 100.0
