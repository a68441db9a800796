# ci: what differs from params/default/05.yaml (sizes, the ci rendering and checkpoints);
# `python -m epidiff.params show ci 05` prints every parameter.
out_dir: outputs/ci/05_eval_kitti
kitti_root: outputs/ci/data/kitti
n_frames: 7
matcher_ckpt: outputs/ci/02_train_matcher/matcher.pt
ddpm_ckpt: outputs/ci/03_train_ddpm/ddpm.pt
graph_ckpt: outputs/ci/04_train_graph_svd/graph.pt
dsac_ckpt: outputs/ci/04_train_graph_svd/dsac.pt
dfm_ckpt: outputs/ci/04_train_graph_svd/dfm.pt
depth_cache: outputs/ci/cache/sgbm
sgbm_num_disparities: 64
table_out: outputs/ci/05_eval_kitti/table1_kitti
repeats: 2
