# paper-mini: what differs from params/paper/03.yaml (sizes, roots, device);
# `python -m epidiff.params show paper-mini 03` prints every parameter.
out_dir: outputs/paper-mini/03_train_ddpm
device: cpu
train:
  epochs: 1
  batch_size: 4
  ckpt_out: outputs/paper-mini/03_train_ddpm/ddpm.pt
  max_steps_per_epoch: 2
task:
  root: ../shared/data/kitti_odometry_mini
  matcher_ckpt: outputs/paper-mini/02_train_matcher/matcher.pt
  frames: 0:31
  max_pairs: 8
  match_cache: outputs/paper-mini/cache/matches
eval_root: ../shared/data/kitti_odometry_mini
eval_seq: '06'
eval_first_frame: 31
eval_pairs: 2
