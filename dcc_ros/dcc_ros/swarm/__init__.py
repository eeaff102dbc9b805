"""`dcc-swarm`: launch the simulator, N agent processes and the monitor; run episodes; summarise.

The package by job: `cli` (the flags and the run), `plan` (pure planning: instance size, parameter files,
agent id lists, discovery and transport), `supervise` (the child processes, the zygote's forks, the status
watch, the ordered stop) and `summary` (the episode records and summary.json).
"""

from dcc_ros.swarm.cli import main

__all__ = ["main"]
