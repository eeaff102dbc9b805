"""ROS 2 launch file (for machines with `ros2 launch`): simulator, monitor and N agents.

    ros2 launch dcc_ros swarm.launch.py policy:=/path/dcc_policy.pt num_agents:=8 map_size:=20 seed:=0

`dcc-swarm` does the same with plain processes (and writes summary.json); this file is the ROS-native way.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _nodes(context):  # noqa: ANN001, ANN202
    n = int(LaunchConfiguration("num_agents").perform(context))
    common = {"num_agents": n, "executor": LaunchConfiguration("executor").perform(context)}
    sim = Node(package="dcc_ros", executable="dcc_sim", name="dcc_sim", output="screen", parameters=[{
        **common,
        "map_size": int(LaunchConfiguration("map_size").perform(context)),
        "seed": int(LaunchConfiguration("seed").perform(context)),
        "test_set": LaunchConfiguration("test_set").perform(context),
        "case": int(LaunchConfiguration("case").perform(context)),
        "trace_path": LaunchConfiguration("trace_path").perform(context),
    }])
    monitor = Node(package="dcc_ros", executable="dcc_monitor", name="dcc_monitor", output="screen",
                   parameters=[{**common, "out_dir": LaunchConfiguration("out_dir").perform(context)}])
    agents = [Node(package="dcc_ros", executable="dcc_agent", name=f"dcc_agent_host_{i}", output="screen",
                   parameters=[{**common, "agent_ids": str(i),
                                "policy": LaunchConfiguration("policy").perform(context),
                                "comm_mode": LaunchConfiguration("comm_mode").perform(context)}])
              for i in range(n)]
    return [monitor, *agents, sim]


def generate_launch_description() -> LaunchDescription:
    args = [DeclareLaunchArgument(name, default_value=value) for name, value in (
        ("policy", ""), ("num_agents", "8"), ("map_size", "20"), ("seed", "0"), ("test_set", ""), ("case", "0"),
        ("comm_mode", ""), ("trace_path", ""), ("out_dir", ""), ("executor", "events"))]
    return LaunchDescription([*args, OpaqueFunction(function=_nodes)])
