# The default Stage-1 and Stage-2 checkpoints on the rendering of notebook 01.
task:
  model:
    # the pose of the selected hypothesis polished by 5 reweighted 8-point solves (Cauchy kernel on
    # the Sampson distance; the paper's single solve is 0)
    pose_irls_steps: 5
