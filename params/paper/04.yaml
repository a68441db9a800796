# paper: 100 epochs on KITTI 00-08 (SGBM depth), M = 5 hypotheses, then the TartanAir fine-tune below.
out_dir: outputs/paper/04_train_graph_svd
device: cuda
train:
  epochs: 100
  batch_size: 8
  lr: 0.001
  ckpt_out: outputs/paper/04_train_graph_svd/graph.pt
  resume: false
  max_steps_per_epoch: null
task:
  data: kitti
  root: /data/kitti
  matcher: Sparse Epi Matcher
  matcher_ckpt: outputs/paper/02_train_matcher/matcher.pt
  refiner_ckpt: outputs/paper/03_train_ddpm/ddpm.pt
  frames: null
  max_baseline: 3
  max_pairs: 100000
  match_cache: outputs/paper/cache/matches
  max_corr: 256
  sigma_px: 0.5
  outlier_ratio: 0.2
  depth_cache: outputs/paper/cache/sgbm
  model:
    n_hyp: 5
    k_knn: 8
    d_model: 64
    n_layers: 2
    w_align: 1.0
    w_epi: 1.0
    w_svd: 1.0
epochs_dsac: 100
epochs_dfm: 100
# the paper's DFM loss and no polish of its estimate (docs/DEVIATIONS.md)
dfm_model: {bce_weight: 0.0, polish_irls_steps: 0, polish_lm_evals: 0}
dsac_ckpt_out: outputs/paper/04_train_graph_svd/dsac.pt
dfm_ckpt_out: outputs/paper/04_train_graph_svd/dfm.pt
eval_root: /data/kitti
eval_seq: "09"
# Stage-3 fine-tune on TartanAir Neighbourhood: about 250 frames after the 100 test frames of
# Table II (notebook 06 evaluates frames 0-99); the paper gives no epoch count, 20 is ours.
finetune_root: /data/tartanair/neighborhood/Easy/P000
finetune_frames: "100:350"
finetune_test_frames: "0:100"
finetune_epochs: 20
finetune_ckpt_out: outputs/paper/04_train_graph_svd/graph_tartanair.pt
