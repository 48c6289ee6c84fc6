"""loopmap core: I/O, odometry, keyframes, loops, pose graph, map, simulator."""

__version__ = "0.1.0"
