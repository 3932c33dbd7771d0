"""The Shadow Hand tasks: their constants (light), the MuJoCo env, the gymnasium ids.

``trainer.hand.constants`` imports nothing heavier than the standard library;
``trainer.hand.env`` brings in MuJoCo and gymnasium-robotics, and
``trainer.hand.registration`` registers the tasks' gymnasium ids.
"""
