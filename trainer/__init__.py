"""Davenport HRL trainer: hand tasks, HER+DDPG, decomposition, chained executor, evaluation.

Importing the package (or any of ``trainer.rotation``) loads neither MuJoCo, torch nor
gymnasium: each subpackage imports what its own concern needs. The gymnasium ids come
from ``trainer.hand.registration``.
"""

__all__ = ["Policy"]


def __getattr__(name: str) -> object:  # lazy: the package itself must stay light
    if name == "Policy":
        from trainer.policy import Policy

        return Policy
    raise AttributeError(name)
