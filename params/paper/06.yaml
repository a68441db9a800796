# TartanAir Neighbourhood, 100 samples (edit the root to your copy).
out_dir: outputs/paper/06_eval_tartanair
tartanair_root: /data/tartanair
matcher_ckpt: outputs/paper/02_train_matcher/matcher.pt
ddpm_ckpt: outputs/paper/03_train_ddpm/ddpm.pt
graph_ckpt: outputs/paper/04_train_graph_svd/graph_tartanair.pt
dsac_ckpt: outputs/paper/04_train_graph_svd/dsac.pt
dfm_ckpt: outputs/paper/04_train_graph_svd/dfm.pt
table_out: outputs/paper/06_eval_tartanair/table2_tartanair
device: cuda
