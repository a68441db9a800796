# ci: what differs from params/default/02.yaml (sizes, the ci rendering and checkpoints);
# `python -m epidiff.params show ci 02` prints every parameter.
# The default pipeline at network input 96x320 (4 x 10 tokens), 2 epochs of 4 steps.
out_dir: outputs/ci/02_train_matcher
train:
  ckpt_out: outputs/ci/02_train_matcher/matcher.pt
  max_steps_per_epoch: 4
task:
  roots: [{depth: auto, layout: kitti, root: outputs/ci/data/kitti}]
  image_hw: [96, 320]
  max_baseline: 2
  max_val_pairs: 4
  precise_bn_pairs: 4
  model:
    tau: 0.65
    top_k: 100
    # no dustbin here: 8 training steps leave a dustbin model with almost no match above tau
    dustbin: false
    trunk: resnet34
    # the configuration default (default sets 8)
    xfeat_keypoints_per_cell: 4
eval_root: outputs/ci/data/kitti
eval_pairs: 3
