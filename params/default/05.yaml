table_out: outputs/default/05_eval_kitti/table1_kitti
# one draw of the unseedable MAGSAC (pymagsac, 0.4-0.8 s a call on 512 matches on 2 cores: two
# draws took half of this notebook's time; the paper profile keeps 5)
repeats: 1
