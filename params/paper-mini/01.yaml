# paper-mini: what differs from params/paper/01.yaml (sizes, roots, device);
# `python -m epidiff.params show paper-mini 01` prints every parameter.
# TartanAir P000): the paper's settings, only sizes, roots and the device changed (a test checks
# this). KITTI 06 frames 0-30 train every stage, frames 31-50 are the held-out and test frames.
out_dir: outputs/paper-mini/01_data_prep
root: ../shared/data/kitti_odometry_mini
seq: '06'
check_pairs: 5
device: cpu
depth_cache: outputs/paper-mini/cache/sgbm
