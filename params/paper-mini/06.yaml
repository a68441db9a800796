# paper-mini: what differs from params/paper/06.yaml (sizes, roots, device);
# `python -m epidiff.params show paper-mini 06` prints every parameter.
out_dir: outputs/paper-mini/06_eval_tartanair
tartanair_root: ../shared/data/tartanair_mini/P000
n_frames: 5
matcher_ckpt: outputs/paper-mini/02_train_matcher/matcher.pt
ddpm_ckpt: outputs/paper-mini/03_train_ddpm/ddpm.pt
graph_ckpt: outputs/paper-mini/04_train_graph_svd/graph_tartanair.pt
dsac_ckpt: outputs/paper-mini/04_train_graph_svd/dsac.pt
dfm_ckpt: outputs/paper-mini/04_train_graph_svd/dfm.pt
table_out: outputs/paper-mini/06_eval_tartanair/table2_tartanair
repeats: 1
device: cpu
first_frame: 5
