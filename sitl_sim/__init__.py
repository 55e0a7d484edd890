"""Bundled lightweight fixed-wing SITL speaking MAVLink 2 over UDP.

Public API: ``Simulator``, ``VehicleConfig``, ``AircraftParams`` (``sitl_sim.model``),
``sitl_sim.guidance.velocity_command`` and friends. Nothing here imports ``mission_planner``.
"""
from .model import AircraftParams, AircraftState, Command, step
from .simulator import DEFAULT_BASE_PORT, Simulator
from .vehicle import DEFAULT_HOME, DEFAULT_RATES_HZ, Vehicle, VehicleConfig

__all__ = ["Simulator", "VehicleConfig", "Vehicle", "AircraftParams", "AircraftState", "Command", "step",
           "DEFAULT_BASE_PORT", "DEFAULT_HOME", "DEFAULT_RATES_HZ"]
