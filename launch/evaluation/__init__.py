"""Evaluation: ``evaluate`` (challenge submission scored by the devkit, in-process or branch-parallel),
``tables`` (the paper's table layout), ``probe`` (a run's fusion retrained on its frozen branches),
``plots`` / ``plot_map`` / ``pictures`` (the figures of ``parallelnet visualize``)."""


class EvaluationError(RuntimeError):
    """Evaluation cannot start (missing checkpoint, unknown split, ...); the message says the fix."""
