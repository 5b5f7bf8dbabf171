"""Compiled kernels against plain NumPy oracles (oracle_numpy.py), at stated tolerances."""
