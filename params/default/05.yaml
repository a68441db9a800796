out_dir: outputs/default/05_eval_kitti
kitti_root: data/rendered/kitti
seq: "09"
n_frames: 100
scale: stereo
methods: all
table_out: outputs/default/05_eval_kitti/table1_kitti
# two runs of the unseedable MAGSAC (pymagsac, about 0.6 s a call on 512 matches on 2 cores; the paper
# profile keeps 5)
repeats: 2
