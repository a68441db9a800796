out_dir: outputs/default/04_train_graph_svd
train_root: data/rendered
train_layout: render
matcher: Sparse Epi Matcher
matcher_ckpt: outputs/default/02_train_matcher/matcher.pt
ckpt_out: outputs/default/04_train_graph_svd/graph.pt
dsac_ckpt_out: outputs/default/04_train_graph_svd/dsac.pt
dfm_ckpt_out: outputs/default/04_train_graph_svd/dfm.pt
eval_root: data/rendered/kitti
eval_seq: "10"
refiner_ckpt: outputs/default/03_train_ddpm/ddpm.pt
max_pairs: 400
epochs: 4
epochs_baselines: 3
