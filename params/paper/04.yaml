# paper: 100 epochs on KITTI 00-08 (SGBM depth), M = 5 hypotheses; the paper also fine-tunes on
# the last ~250 TartanAir frames (run again with train_layout tartanair and resume).
out_dir: outputs/paper/04_train_graph_svd
epochs: 100
epochs_baselines: 100
train_root: /data/kitti
train_layout: kitti
matcher: Sparse Epi Matcher
matcher_ckpt: outputs/paper/02_train_matcher/matcher.pt
max_pairs: 100000
n_hyp: 5
ckpt_out: outputs/paper/04_train_graph_svd/graph.pt
dsac_ckpt_out: outputs/paper/04_train_graph_svd/dsac.pt
dfm_ckpt_out: outputs/paper/04_train_graph_svd/dfm.pt
eval_root: /data/kitti
eval_seq: "09"
refiner_ckpt: outputs/paper/03_train_ddpm/ddpm.pt
match_cache: outputs/paper/cache/matches
device: cuda
max_steps_per_epoch: 0
depth_cache: outputs/paper/cache/sgbm
