"""The simulated capture world: subjects, calibration targets, OAK-like RGB-D cameras, clocks and faults.

Importable without a daemon; everything is seeded and deterministic.
"""
