out_dir: outputs/default/07_figures
profile: default
outputs_root: outputs/default
figures_dir: figures
