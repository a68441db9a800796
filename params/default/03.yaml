out_dir: outputs/default/03_train_ddpm
train_root: data/rendered
train_layout: render
matcher: Sparse Epi Matcher
matcher_ckpt: outputs/default/02_train_matcher/matcher.pt
ckpt_out: outputs/default/03_train_ddpm/ddpm.pt
eval_root: data/rendered/kitti
eval_seq: "10"
max_pairs: 400
epochs: 300
