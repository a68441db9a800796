# ci: what differs from params/default/01.yaml (sizes, the ci rendering and checkpoints);
# `python -m epidiff.params show ci 01` prints every parameter.
out_dir: outputs/ci/01_data_prep
root: outputs/ci/data
render_height: 160
render_width: 512
render_frames_eval: 12
render_frames_train: 6
render_frames_tartanair: 10
render_texture_size: 256  # 256 texels a side (default 512): a quarter of the texture synthesis, most of the rendering time
max_baseline: 2
check_pairs: 4
depth_cache: outputs/ci/cache/sgbm
sgbm_num_disparities: 64
