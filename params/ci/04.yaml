# ci: tiny and fast, on the ci rendering; SIFT correspondences.
out_dir: outputs/ci/04_train_graph_svd
epochs: 1
epochs_baselines: 1
batch_size: 4
train_root: outputs/ci/data
matcher: SIFT
max_baseline: 2
max_pairs: 16
max_corr: 96
d_model: 32
n_layers: 1
ckpt_out: outputs/ci/04_train_graph_svd/graph.pt
dsac_ckpt_out: outputs/ci/04_train_graph_svd/dsac.pt
dfm_ckpt_out: outputs/ci/04_train_graph_svd/dfm.pt
max_steps_per_epoch: 3
eval_root: outputs/ci/data/kitti
eval_frames: 4
