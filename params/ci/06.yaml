# ci: what differs from params/default/06.yaml (sizes, the ci rendering and checkpoints);
# `python -m epidiff.params show ci 06` prints every parameter.
out_dir: outputs/ci/06_eval_tartanair
tartanair_root: outputs/ci/data/tartanair
n_frames: 6
matcher_ckpt: outputs/ci/02_train_matcher/matcher.pt
ddpm_ckpt: outputs/ci/03_train_ddpm/ddpm.pt
graph_ckpt: outputs/ci/04_train_graph_svd/graph.pt
dsac_ckpt: outputs/ci/04_train_graph_svd/dsac.pt
dfm_ckpt: outputs/ci/04_train_graph_svd/dfm.pt
table_out: outputs/ci/06_eval_tartanair/table2_tartanair
