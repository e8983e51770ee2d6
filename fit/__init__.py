"""Fitting, prediction and evaluation. ``fit.load_model(path).predict(trial)`` is the
Python API used by the planner and the runner."""

from __future__ import annotations


def load_model(path):
    """Load a MODEL_DIR written by ``python -m fit.train`` (see :mod:`fit.model`)."""
    from fit.model import load_model as _load

    return _load(path)
