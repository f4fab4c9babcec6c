"""The model-free side: what a real robot would run, given joint readings and tracked image points.

Memory of raw samples, robust Jacobian estimators, exploration, image geometry, validity, teaching,
the BiRRT planner and the uncalibrated visual servo. Every module here imports jax, numpy and optax
only (and each other); nothing from ``vmrrt.world`` or MuJoCo (``tests/test_boundary.py``).
"""
