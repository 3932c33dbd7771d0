"""Chained episodes: a goal decomposed into one-axis stages, each run by its primitive.

``request`` (what an episode asks and records), ``planner`` (which stages, with which
primitives, and ``converge``'s re-plans), ``episodes`` (one generator per episode
kind), ``driver`` (many episodes stepped in lockstep, one batched actor call per policy)
and ``executor`` (the whole, with its pool of envs).
"""
