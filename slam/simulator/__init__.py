"""LiDAR session simulator: the ground truth behind loopmap's tests and demo.

* :mod:`slam.simulator.scenario` -- the :class:`Scenario` model (everything that makes a
  session, and its YAML file) and :func:`random_scenario` (a whole scenario from a seed);
* :mod:`slam.simulator.world` -- the orchard and vineyard blocks and the office floor as
  ray-castable meshes (material per triangle, analytic terrain, seeded layout, seasons);
* :mod:`slam.simulator.sensor` -- VLP-16 / HDL-32E / OS1-64 beam patterns and a Livox-like
  rosette, per-column motion distortion, noise, dropouts and intensity;
* :mod:`slam.simulator.trajectory` -- routes of lines, arcs and clothoids with gear changes and
  a speed profile, the vehicle on the terrain, stops, back-ups and sway;
* :mod:`slam.simulator.people` -- people walking the office corridors (cast per ray);
* :mod:`slam.simulator.session` -- scenario -> world + route + sensor -> scans and ground truth.

``pipelines.simulate.run_simulate(scenario=..., out=...)`` writes a session to disk (bag, TUM
ground truth, world.json, scenario.yaml).  Open3D is only imported once rays are cast.
"""

from slam.simulator.scenario import Scenario, load_scenario, random_scenario
from slam.simulator.sensor import SENSORS, SensorPreset, get_sensor
from slam.simulator.session import Simulation, SimulationConfig
from slam.simulator.world import SEASONS, WORLDS, World, build_world

__all__ = [
    "SEASONS",
    "SENSORS",
    "Scenario",
    "SensorPreset",
    "Simulation",
    "SimulationConfig",
    "WORLDS",
    "World",
    "build_world",
    "get_sensor",
    "load_scenario",
    "random_scenario",
]
