out_dir: outputs/default/06_eval_tartanair
tartanair_root: data/rendered/tartanair
env: neighborhood
difficulty: Easy
traj: P000
n_frames: 100
scale: stereo
methods: all
table_out: outputs/default/06_eval_tartanair/table2_tartanair
# one draw of the unseedable MAGSAC (pymagsac, 0.4-0.8 s a call on 512 matches on 2 cores: two
# draws took half of this notebook's time; the paper profile keeps 5)
repeats: 1
