"""Evaluation: metrics (eval.metrics), pipelines and tables; import the submodules directly."""
