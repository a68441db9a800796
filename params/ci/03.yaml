# ci: tiny and fast, on the ci rendering and the ci Stage-1 checkpoint.
out_dir: outputs/ci/03_train_ddpm
epochs: 2
batch_size: 4
train_root: outputs/ci/data
matcher: SIFT
matcher_ckpt: outputs/ci/02_train_matcher/matcher.pt
max_baseline: 2
max_pairs: 24
max_corr: 128
num_steps: 20
ddim_steps: 5
d_model: 32
n_layers: 2
ckpt_out: outputs/ci/03_train_ddpm/ddpm.pt
max_steps_per_epoch: 4
eval_root: outputs/ci/data/kitti
eval_pairs: 3
