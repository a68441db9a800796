out_dir: outputs/ci/07_figures
profile: ci
outputs_root: outputs/ci
figures_dir: outputs/ci/figures
