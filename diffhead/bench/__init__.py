"""The evaluation protocol: frozen episodes, `evaluate(policy, ...) -> Report`."""

from diffhead.bench.episodes import Episodes, episodes
from diffhead.bench.evaluate import evaluate
from diffhead.bench.report import CRITERIA, Report

__all__ = ["CRITERIA", "Episodes", "Report", "episodes", "evaluate"]
