# The default Stage-1 checkpoint's matches of the rendering of notebook 01.
train:
  # With the XFeat-trunk Stage 1 a pair holds up to 512 matches: the denoiser trains on the
  # best 128 by score (task max_corr), for 30 epochs (300 epochs over 512 took 29 s each on
  # 2 cores).
  epochs: 30
task:
  max_corr: 128
  model:
    # refinement, run on every pair by notebooks 04-06: 5 DDIM steps, the mean of 2 draws (an
    # eighth of the cost of 10 steps and 8 draws)
    ddim_steps: 5
    refine_samples: 2
