# paper-mini: params/paper/07.yaml on the real excerpts (sizes, roots, device changed).
out_dir: outputs/paper-mini/07_figures
profile: paper-mini
outputs_root: outputs/paper-mini
figures_dir: outputs/paper-mini/figures
device: cpu
