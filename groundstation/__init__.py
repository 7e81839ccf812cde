"""Crazyflie ground station: CLI, configuration, per-drone pipeline, scheduler and views."""

__version__ = "0.1.0"
