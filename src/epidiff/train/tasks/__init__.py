"""Training tasks of the three stages; importing this package registers them with
:func:`epidiff.train.task_registry.register_task`.

- ``"matcher"``: Stage 1, the Sparse Epi Matcher (:mod:`epidiff.train.tasks.matcher_task`).
"""

from .matcher_task import MatcherTask, MatcherTaskConfig, make_matcher_task

__all__ = ["MatcherTask", "MatcherTaskConfig", "make_matcher_task"]
