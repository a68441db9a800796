# paper-mini: params/paper/03.yaml on the real excerpts (sizes, roots, device changed).
out_dir: outputs/paper-mini/03_train_ddpm
epochs: 1
train_root: ../shared/data/kitti_odometry_mini
train_layout: kitti
matcher: Sparse Epi Matcher
matcher_ckpt: outputs/paper-mini/02_train_matcher/matcher.pt
max_pairs: 8
ckpt_out: outputs/paper-mini/03_train_ddpm/ddpm.pt
eval_root: ../shared/data/kitti_odometry_mini
eval_seq: "06"
match_cache: outputs/paper-mini/cache/matches
device: cpu
max_steps_per_epoch: 2
batch_size: 4
train_frames: "0:31"
eval_first_frame: 31
eval_pairs: 2
other_matchers: ""  # the refiner on other matchers' matches is our extra, not the paper's: none here
