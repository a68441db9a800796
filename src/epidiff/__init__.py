"""EpiDiffVO reproduction suite: geometry-aware epipolar diffusion for visual odometry."""

__version__ = "0.1.0"
