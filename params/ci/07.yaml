# ci: what differs from params/default/07.yaml (sizes, the ci rendering and checkpoints);
# `python -m epidiff.params show ci 07` prints every parameter.
out_dir: outputs/ci/07_figures
profile: ci
outputs_root: outputs/ci
figures_dir: outputs/ci/figures
seeds_json: outputs/ci/figures/seeds.json
