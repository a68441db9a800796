# default: the embedded demo (`make reproduce`). The notebook defaults are this profile; the
# values are restated so that the run's settings are visible in one place.
out_dir: outputs/default/01_data_prep
dataset: render
root: data/rendered
seq: "09"
render_height: 376
render_width: 1241
render_frames_eval: 100
render_frames_train: 40
render_frames_tartanair: 100
noise_sigma: 2.0
blur_px: 1.0
exposure_jitter: 0.03
max_baseline: 3
