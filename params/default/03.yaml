out_dir: outputs/default/03_train_ddpm
train_root: data/rendered
train_layout: render
matcher: Sparse Epi Matcher
matcher_ckpt: outputs/default/02_train_matcher/matcher.pt
ckpt_out: outputs/default/03_train_ddpm/ddpm.pt
eval_root: data/rendered/kitti
eval_seq: "10"
max_pairs: 400
# With the XFeat-trunk Stage 1 a pair holds up to 512 matches (about 50 before): the denoiser
# trains on the best 128 by score, for 60 epochs (300 epochs over 512 took 29 s each on 2 cores).
epochs: 60
max_corr: 128
