# paper: the paper's settings on the real datasets (edit the roots to your copies).
# Network input 480x640, tau 0.65, M = 5 hypotheses, epochs 100 / 150 / 100 (notebooks 02-04),
# KITTI 00-08 for training and 09 for testing.
out_dir: outputs/paper/01_data_prep
dataset: kitti
root: /data/kitti
check_pairs: 20
device: cuda
depth_cache: outputs/paper/cache/sgbm
