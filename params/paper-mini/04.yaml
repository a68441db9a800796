# paper-mini: what differs from params/paper/04.yaml (sizes, roots, device);
# `python -m epidiff.params show paper-mini 04` prints every parameter.
out_dir: outputs/paper-mini/04_train_graph_svd
device: cpu
train:
  epochs: 1
  batch_size: 4
  ckpt_out: outputs/paper-mini/04_train_graph_svd/graph.pt
  max_steps_per_epoch: 2
task:
  root: ../shared/data/kitti_odometry_mini
  matcher_ckpt: outputs/paper-mini/02_train_matcher/matcher.pt
  refiner_ckpt: outputs/paper-mini/03_train_ddpm/ddpm.pt
  frames: 0:31
  max_pairs: 8
  match_cache: outputs/paper-mini/cache/matches
  depth_cache: outputs/paper-mini/cache/sgbm
epochs_dsac: 1
epochs_dfm: 1
dsac_ckpt_out: outputs/paper-mini/04_train_graph_svd/dsac.pt
dfm_ckpt_out: outputs/paper-mini/04_train_graph_svd/dfm.pt
eval_root: ../shared/data/kitti_odometry_mini
eval_seq: '06'
eval_first_frame: 31
eval_frames: 3
finetune_root: ../shared/data/tartanair_mini/P000
finetune_frames: 0:5
finetune_test_frames: '5:10'
finetune_epochs: 1
finetune_ckpt_out: outputs/paper-mini/04_train_graph_svd/graph_tartanair.pt
