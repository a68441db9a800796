out_dir: outputs/paper/05_eval_kitti
kitti_root: /data/kitti
seq: "09"
n_frames: 100
scale: stereo
methods: all
matcher_ckpt: outputs/paper/02_train_matcher/matcher.pt
ddpm_ckpt: outputs/paper/03_train_ddpm/ddpm.pt
graph_ckpt: outputs/paper/04_train_graph_svd/graph.pt
dsac_ckpt: outputs/paper/04_train_graph_svd/dsac.pt
dfm_ckpt: outputs/paper/04_train_graph_svd/dfm.pt
depth_cache: outputs/paper/cache/sgbm
table_out: outputs/paper/05_eval_kitti/table1_kitti
repeats: 5
device: cuda
refiner_guard: null  # the paper hands every refined match to the estimator (no guard)
