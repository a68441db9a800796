# paper-mini: what differs from params/paper/02.yaml (sizes, roots, device);
# `python -m epidiff.params show paper-mini 02` prints every parameter.
out_dir: outputs/paper-mini/02_train_matcher
device: cpu
train:
  epochs: 1
  batch_size: 2
  ckpt_out: outputs/paper-mini/02_train_matcher/matcher.pt
  max_steps_per_epoch: 2
task:
  roots: [{depth: auto, frames: [0, 31], layout: kitti, root: ../shared/data/kitti_odometry_mini, seqs: ['06']}]
  image_hw: [240, 320]
  max_val_pairs: 2
  precise_bn_pairs: 2
  model:
    # half of the 10 x 10 tokens at 240x320, the ratio of the paper profile (200 of 400)
    top_k: 50
eval_root: ../shared/data/kitti_odometry_mini
eval_seq: '06'
eval_pairs: 2
eval_first_frame: 31
