"""Closed-loop evaluation: roll any Policy out on the built-in suite, Wilson intervals, tables and JSON."""

from himem.eval.rollout import EVAL_SEED_START, EpisodeResult, rollout, summarize, wilson_interval

__all__ = ["EVAL_SEED_START", "EpisodeResult", "rollout", "summarize", "wilson_interval"]
