# paper: 150 epochs on KITTI 00-08 (real root), Stage-1 correspondences.
out_dir: outputs/paper/03_train_ddpm
epochs: 150
train_root: /data/kitti
train_layout: kitti
matcher: Sparse Epi Matcher
matcher_ckpt: outputs/paper/02_train_matcher/matcher.pt
max_pairs: 100000
ckpt_out: outputs/paper/03_train_ddpm/ddpm.pt
eval_root: /data/kitti
eval_seq: "09"
match_cache: outputs/paper/cache/matches
device: cuda
max_steps_per_epoch: 0
other_matchers: ""  # the refiner on other matchers' matches is our extra, not the paper's: none here
