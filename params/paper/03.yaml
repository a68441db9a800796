# paper: 150 epochs on KITTI 00-08 (real root), Stage-1 correspondences.
out_dir: outputs/paper/03_train_ddpm
device: cuda
train:
  epochs: 150
  ckpt_out: outputs/paper/03_train_ddpm/ddpm.pt
task:
  data: kitti
  root: /data/kitti
  matcher_ckpt: outputs/paper/02_train_matcher/matcher.pt
  max_pairs: 100000
  match_cache: outputs/paper/cache/matches
  # no shift of the positions (the paper describes none; its extra perturbation is sigma_px)
  pos_shift: 0.0
  model:
    # the paper's DDPM (docs/DEVIATIONS.md): both projections of Sec. III-E, a chain ending at
    # N(0, I), no consensus features, the plain Sampson L_samp
    target: paper
    prior: zero
    geo_features: false
    samp_robust: none
    consensus_polish_evals: 0
eval_root: /data/kitti
eval_seq: "09"
other_matchers: ""  # the refiner on other matchers' matches is our extra, not the paper's: none here
