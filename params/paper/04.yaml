# paper: 100 epochs on KITTI 00-08 (SGBM depth), M = 5 hypotheses, then the TartanAir fine-tune below.
out_dir: outputs/paper/04_train_graph_svd
epochs: 100
epochs_baselines: 100
train_root: /data/kitti
train_layout: kitti
matcher: Sparse Epi Matcher
matcher_ckpt: outputs/paper/02_train_matcher/matcher.pt
max_pairs: 100000
n_hyp: 5
ckpt_out: outputs/paper/04_train_graph_svd/graph.pt
dsac_ckpt_out: outputs/paper/04_train_graph_svd/dsac.pt
dfm_ckpt_out: outputs/paper/04_train_graph_svd/dfm.pt
eval_root: /data/kitti
eval_seq: "09"
refiner_ckpt: outputs/paper/03_train_ddpm/ddpm.pt
match_cache: outputs/paper/cache/matches
device: cuda
max_steps_per_epoch: 0
depth_cache: outputs/paper/cache/sgbm
# Stage-3 fine-tune on TartanAir Neighbourhood: about 250 frames after the 100 test frames of
# Table II (notebook 06 evaluates frames 0-99); the paper gives no epoch count, 20 is ours.
finetune_root: /data/tartanair/neighborhood/Easy/P000
finetune_frames: "100:350"
finetune_test_frames: "0:100"
finetune_epochs: 20
finetune_ckpt_out: outputs/paper/04_train_graph_svd/graph_tartanair.pt
