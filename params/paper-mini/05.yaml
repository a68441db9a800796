# paper-mini: what differs from params/paper/05.yaml (sizes, roots, device);
# `python -m epidiff.params show paper-mini 05` prints every parameter.
out_dir: outputs/paper-mini/05_eval_kitti
kitti_root: ../shared/data/kitti_odometry_mini
seq: '06'
n_frames: 4
matcher_ckpt: outputs/paper-mini/02_train_matcher/matcher.pt
ddpm_ckpt: outputs/paper-mini/03_train_ddpm/ddpm.pt
graph_ckpt: outputs/paper-mini/04_train_graph_svd/graph.pt
dsac_ckpt: outputs/paper-mini/04_train_graph_svd/dsac.pt
dfm_ckpt: outputs/paper-mini/04_train_graph_svd/dfm.pt
depth_cache: outputs/paper-mini/cache/sgbm
table_out: outputs/paper-mini/05_eval_kitti/table1_kitti
repeats: 1
device: cpu
first_frame: 31
