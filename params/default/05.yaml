out_dir: outputs/default/05_eval_kitti
kitti_root: data/rendered/kitti
seq: "09"
n_frames: 100
scale: stereo
methods: all
table_out: outputs/default/05_eval_kitti/table1_kitti
repeats: 5
