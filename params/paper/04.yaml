# paper: 100 epochs on KITTI 00-08 (SGBM depth), M = 5 hypotheses, then the TartanAir fine-tune below.
out_dir: outputs/paper/04_train_graph_svd
device: cuda
train:
  epochs: 100
  ckpt_out: outputs/paper/04_train_graph_svd/graph.pt
task:
  data: kitti
  root: /data/kitti
  matcher_ckpt: outputs/paper/02_train_matcher/matcher.pt
  refiner_ckpt: outputs/paper/03_train_ddpm/ddpm.pt
  max_pairs: 100000
  match_cache: outputs/paper/cache/matches
  # no synthetic corruption of the training matches (the paper describes none)
  sigma_px: 0.0
  outlier_ratio: 0.0
  depth_cache: outputs/paper/cache/sgbm
  model:
    # one pass of the graph transformer, L_epi the epipolar residual, the single weighted SVD
    n_iters: 1
    epi_mode: residual
    pose_irls_steps: 0
epochs_dsac: 100
epochs_dfm: 100
# the published DFM (docs/DEVIATIONS.md): softmax weights, its loss, the last iteration, no polish
dfm_model: {weights: softmax, bce_weight: 0.0, select_iteration: last, polish_irls_steps: 0,
            polish_lm_evals: 0}
# DSAC as published (docs/DEVIATIONS.md): every refinement step taken, unguarded
dsac_model: {refine_guard: false}
dsac_ckpt_out: outputs/paper/04_train_graph_svd/dsac.pt
dfm_ckpt_out: outputs/paper/04_train_graph_svd/dfm.pt
eval_root: /data/kitti
eval_seq: "09"
# Stage-3 fine-tune on TartanAir Neighbourhood; notebook 06 evaluates frames 0-99 (Table II).
# The paper fine-tunes on the last ~250 frames of the trajectory: "-250:" counts from its end
# (notebook 04 refuses it where the trajectory is too short to keep them apart from frames
# 0-99). The paper gives no epoch count, 20 is ours.
finetune_root: /data/tartanair/neighborhood/Easy/P000
finetune_frames: "-250:"
finetune_epochs: 20
finetune_ckpt_out: outputs/paper/04_train_graph_svd/graph_tartanair.pt
