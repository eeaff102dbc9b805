"""ROS 2 launch file (for machines with `ros2 launch`): simulator, monitor and N agents.

    ros2 launch dcc_ros swarm.launch.py policy:=/path/dcc_policy.pt num_agents:=8 map_size:=20 seed:=0

`dcc-swarm` does the same with plain processes (and writes summary.json); this file is the ROS-native way.
Both start from the defaults file, config/swarm.yaml; the launch arguments (`dcc_ros.params.LAUNCH_ARGUMENTS`)
override it. Like `dcc-swarm`, it runs every node on UDP over loopback without shared memory
(`dcc_ros.transport`) unless FASTRTPS_DEFAULT_PROFILES_FILE is set, and signs every protocol message
(`dcc_ros.keys.launch_key_env`): with DCC_SWARM_KEY's key, the key file `swarm_key_file:=PATH` (mode 0600, or
DCC_SWARM_KEY_FILE) names, or a fresh key; `no_auth:=true` is the only way to run unsigned. Every node allocates
through Ray's jemalloc, preloaded (`dcc_ros.heap_stats.malloc_env`), unless `malloc:=glibc`.
"""

import os
from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable, UnsetEnvironmentVariable
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from dcc_ros.heap_stats import MALLOCS, PRELOAD_ENV, malloc_env
from dcc_ros.keys import launch_key_env
from dcc_ros.params import AGENTS, LAUNCH_ARGUMENTS, MONITOR, SIM, launch_parameters, load_defaults
from dcc_ros.transport import profile_env

# Beside this file in the source tree and in the installed share/dcc_ros alike.
DEFAULTS = load_defaults(Path(__file__).resolve().parents[1] / "config" / "swarm.yaml")
LOOPBACK_PROFILE = Path(__file__).resolve().parents[1] / "config" / "fastdds_loopback.xml"


def _nodes(context):  # noqa: ANN001, ANN202
    params = launch_parameters(DEFAULTS, {name: LaunchConfiguration(name).perform(context)
                                          for name in LAUNCH_ARGUMENTS})
    sim = Node(package="dcc_ros", executable="dcc_sim", name="dcc_sim", output="screen", parameters=[params[SIM]])
    monitor = Node(package="dcc_ros", executable="dcc_monitor", name="dcc_monitor", output="screen",
                   parameters=[params[MONITOR]])
    agents = [Node(package="dcc_ros", executable="dcc_agent", name=f"dcc_agent_host_{i}", output="screen",
                   parameters=[{**params[AGENTS], "agent_ids": str(i)}])
              for i in range(params[SIM]["num_agents"])]
    no_auth = LaunchConfiguration("no_auth").perform(context).strip().lower() in ("true", "1", "yes")
    key_env = launch_key_env(os.environ, no_auth, LaunchConfiguration("swarm_key_file").perform(context))
    # Before the nodes: each takes the launch's environment as it stands when it starts.
    keys = [UnsetEnvironmentVariable(name) if value is None else SetEnvironmentVariable(name, value)
            for name, value in key_env.items()]
    malloc = LaunchConfiguration("malloc").perform(context)
    allocator = ([SetEnvironmentVariable(PRELOAD_ENV, malloc_env(dict(os.environ), malloc)[PRELOAD_ENV])]
                 if malloc == "jemalloc" else [])
    return [*keys, *allocator, monitor, *agents, sim]


def generate_launch_description() -> LaunchDescription:
    args = [DeclareLaunchArgument(name, default_value=str(DEFAULTS[sections[0]][name]))
            for name, sections in LAUNCH_ARGUMENTS.items()]
    args += [DeclareLaunchArgument("no_auth", default_value="false", description="run unsigned (no swarm key)"),
             DeclareLaunchArgument("swarm_key_file", default_value="",
                                   description="the swarm key from this file (hex, mode 0600) instead of a fresh one"),
             DeclareLaunchArgument("malloc", default_value="jemalloc", choices=list(MALLOCS),
                                   description="every node's allocator (jemalloc: Ray's, preloaded)")]
    transport = [SetEnvironmentVariable(name, value)
                 for name, value in profile_env(LOOPBACK_PROFILE, os.environ).items()]
    return LaunchDescription([*args, *transport, OpaqueFunction(function=_nodes)])
