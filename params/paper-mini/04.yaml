# paper-mini: params/paper/04.yaml on the real excerpts (sizes, roots, device changed).
out_dir: outputs/paper-mini/04_train_graph_svd
epochs: 1
epochs_baselines: 1
train_root: ../shared/data/kitti_odometry_mini
train_layout: kitti
matcher: Sparse Epi Matcher
matcher_ckpt: outputs/paper-mini/02_train_matcher/matcher.pt
max_pairs: 12
n_hyp: 5
ckpt_out: outputs/paper-mini/04_train_graph_svd/graph.pt
dsac_ckpt_out: outputs/paper-mini/04_train_graph_svd/dsac.pt
dfm_ckpt_out: outputs/paper-mini/04_train_graph_svd/dfm.pt
eval_root: ../shared/data/kitti_odometry_mini
eval_seq: "06"
refiner_ckpt: outputs/paper-mini/03_train_ddpm/ddpm.pt
match_cache: outputs/paper-mini/cache/matches
device: cpu
max_steps_per_epoch: 2
depth_cache: outputs/paper-mini/cache/sgbm
batch_size: 4
train_frames: "0:31"
eval_first_frame: 31
eval_frames: 4
