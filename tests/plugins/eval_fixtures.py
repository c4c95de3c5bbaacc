"""Experiments for tests/test_evaluation.py: a trial that raises, and one whose process dies.

They exercise the batch machinery's failure paths (a crash must become a record with its seed
and reason); the successful path is tested with the real ``stand`` experiment.
"""

import os

from keizoku.benchmarks.evaluation import Experiment


def _trial(seed, options):
    if seed == 1:
        raise RuntimeError("trial raised on purpose")
    if seed == 2:
        os._exit(3)  # the worker process dies without a result
    return {"success": True, "reason": "", "value": seed * 10}


FLAKY = Experiment(name="flaky", description="seed 1 raises, seed 2 kills its worker", trial=_trial,
                   default_seeds=3, timeout_s=120.0)
