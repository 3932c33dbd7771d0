"""Davenport HRL trainer: hand tasks, HER+DDPG, decomposition, chained executor, evaluation."""

from trainer.tasks import register as _register

_register()

__all__ = ["Policy"]


def __getattr__(name: str):  # lazy: importing the tasks must not pull in torch
    if name == "Policy":
        from trainer.checkpoint import Policy

        return Policy
    raise AttributeError(name)
