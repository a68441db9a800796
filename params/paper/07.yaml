out_dir: outputs/paper/07_figures
profile: paper
outputs_root: outputs/paper
figures_dir: figures/paper_profile
device: cuda
seeds_json: figures/paper_profile/seeds.json
