# paper-mini: what differs from params/paper/07.yaml (sizes, roots, device);
# `python -m epidiff.params show paper-mini 07` prints every parameter.
out_dir: outputs/paper-mini/07_figures
profile: paper-mini
outputs_root: outputs/paper-mini
figures_dir: outputs/paper-mini/figures
device: cpu
seeds_json: outputs/paper-mini/figures/seeds.json
