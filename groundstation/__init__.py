"""Flocking ground station: distributed MPC (consensus ADMM) for vehicle swarms."""

__version__ = "0.1.0"
