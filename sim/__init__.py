"""The intersection simulator: map, dynamics, collision geometry, sensors, rewards, metrics."""

from sim.config import SimConfig
from sim.env import IntersectionEnv
from sim.map import arterial_map
from sim.scenario import Scenario, generate

__all__ = ["IntersectionEnv", "Scenario", "SimConfig", "arterial_map", "generate"]
