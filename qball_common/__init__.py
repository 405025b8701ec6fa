"""Shared leaf helpers of every package: the layers' floor.

``sitl`` and ``autopilot`` never import each other; what both need (signing, geodesy, the truth
record, the paper's numbers, ...) lives here, with no dependency on any other package of the
project (``tests/unit/test_layering.py``).
"""
