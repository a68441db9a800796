# default: the embedded demo on the rendering of notebook 01, the default Stage-1 and Stage-2
# checkpoints.
out_dir: outputs/default/04_train_graph_svd
train:
  epochs: 4
  batch_size: 8
  lr: 0.001
  ckpt_out: outputs/default/04_train_graph_svd/graph.pt
  resume: false
  max_steps_per_epoch: null
task:
  data: render
  root: data/rendered
  matcher: Sparse Epi Matcher
  matcher_ckpt: outputs/default/02_train_matcher/matcher.pt
  refiner_ckpt: outputs/default/03_train_ddpm/ddpm.pt
  frames: null
  max_baseline: 3
  max_pairs: 400
  match_cache: outputs/cache/matches
  max_corr: 256
  sigma_px: 0.5
  outlier_ratio: 0.2
  depth_cache: outputs/cache/sgbm
  model:
    n_hyp: 5
    k_knn: 8
    d_model: 64
    n_layers: 2
    w_align: 1.0
    w_epi: 1.0
    w_svd: 1.0
    # the pose of the selected hypothesis polished by 5 reweighted 8-point solves (Cauchy kernel on
    # the Sampson distance; the paper's single solve is 0)
    pose_irls_steps: 5
# DSAC is best after a few epochs (40 were worse on rendered seq 09: RTE 0.045 -> 0.111 m); DFM
# needs more (3 -> 30 epochs: val e_dist 0.198 -> 0.067)
epochs_dsac: 3
epochs_dfm: 30
# DFM (ours): an inlier loss on its weights (bce_weight) and the selected E polished by 20
# reweighted 8-point solves and a robust fit on the essential manifold; rendered seq 09, 33
# pairs, oracle scale: RRE 0.60 -> 0.036 deg, RTE 0.17 -> 0.014 m
dfm_model: {bce_weight: 0.3, polish_irls_steps: 20, polish_lm_evals: 20}
dsac_ckpt_out: outputs/default/04_train_graph_svd/dsac.pt
dfm_ckpt_out: outputs/default/04_train_graph_svd/dfm.pt
eval_root: data/rendered/kitti
eval_seq: "10"
