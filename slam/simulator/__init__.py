"""LiDAR session simulator: the ground truth behind loopmap's tests and demo.

* :mod:`slam.simulator.world` -- the orchard block and the office floor as ray-castable meshes
  (material per triangle, analytic terrain, seeded layout, seasons);
* :mod:`slam.simulator.sensor` -- VLP-16 / HDL-32E / OS1-64 beam patterns, per-column
  motion distortion, noise, dropouts and intensity;
* :mod:`slam.simulator.trajectory` -- routes of lines, arcs and clothoids with a speed profile,
  the vehicle on the terrain;
* :mod:`slam.simulator.session` -- world + route + sensor -> scans and ground truth.

``pipelines.simulate.run_simulate`` writes a session to disk (bag, TUM ground truth, world.json).
Open3D is only imported once rays are cast.
"""

from slam.simulator.sensor import SENSORS, SensorPreset, get_sensor
from slam.simulator.session import Simulation, SimulationConfig
from slam.simulator.world import SEASONS, WORLDS, World, build_world

__all__ = [
    "SEASONS",
    "SENSORS",
    "SensorPreset",
    "Simulation",
    "SimulationConfig",
    "WORLDS",
    "World",
    "build_world",
    "get_sensor",
]
