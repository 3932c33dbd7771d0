"""Rotations: quaternion maths, request checks and the Davenport decomposition.

The light core of the project: these modules import numpy and nothing heavier (no
MuJoCo, torch or gymnasium), so a client, the service's schemas or a notebook can
plan a chained rotation without the simulator or the networks.
"""
