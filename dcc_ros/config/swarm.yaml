# The defaults of every dcc_ros node, one section per node (ros2 params-file form:
# `dcc_sim --ros-args --params-file dcc_ros/config/swarm.yaml`). dcc-swarm and launch/swarm.launch.py start
# from these values, their flags and launch arguments override them; the nodes' own defaults equal them
# (dcc_ros.params; tests/test_params.py). The shield's tuning (stall and rescue steps) is dcc_core.planning.shield's,
# shared with dcc-eval, so it is not repeated here. Floats keep their ".0": a parameter's type is fixed.
dcc_sim:
  ros__parameters:
    test_set: ""          # a test-set file; else instance_file; else a random instance from seed
    instance_file: ""     # .npz of grid, starts, goals (dcc-swarm --map writes one)
    case: 0
    map_size: 20
    num_agents: 8
    seed: 0
    density: 0.3
    max_steps: 0          # 0: by size, 256 up to 40x40, 386 up to 80x80 (the paper's), more beyond
    episodes: 1
    step_deadline_s: 10.0
    lost_after_steps: 2
    start_timeout_s: 180.0  # forked agents match in seconds (64: about 14 s); 128 on 80x80 about a minute
    wait_for_peers: true
    wait_for_monitor: false # the first episode also waits for the monitor (dcc-swarm and the launch file: true)
    resolution: 1.0       # metres per cell of the OccupancyGrid
    origin_x: 0.0         # metres: the map frame's point at cell (0, 0)'s corner
    origin_y: 0.0
    trace_path: ""
    result_path: ""
    instance_path: ""     # .npz of grid, starts, goals, for renderers
    pose_source: grid     # grid, or robots: cells from /agent_<i>/pose
    robot_deadline_s: 30.0
    robot_pose_type: pose_stamped  # or pose_with_covariance (localization's output, e.g. AMCL)
    robot_pose_topic: pose  # under /agent_<i>; amcl_pose for nav2's AMCL
    shield: none          # none (the paper's rule), cs-pibt (central), or distributed (the agents agree)
    shield_top_priority: false
    lifelong: false       # lifelong MAPF: a new goal on arrival; the episode runs max_steps steps
    tasks: seeded         # lifelong: seeded random free cells, or a task file (dcc_core.world.tasks)
    task_seed: 0
    executor: events      # every node: events (rclpy's C++ EventsExecutor) or single (SingleThreadedExecutor)
dcc_monitor:
  ros__parameters:
    num_agents: 8
    out_dir: ""           # empty: count and publish CommStats, write no files
    bag_path: ""          # a rosbag2 of the protocol topics
    bag_storage: mcap     # mcap (Jazzy's default) or sqlite3
    best_effort: false
    inbox_writers: 0      # writers per agent inbox to match before ready (dcc-swarm: the other agents, up to 32)
    executor: events
dcc_agent_host:           # one agent process (agent_ids is its own: "3", "0,2,5", "4-7")
  ros__parameters:
    policy: ""            # the TorchScript policy file (required)
    precreate_publishers: true
    shared_weights_dir: ""
    num_agents: 0         # 0: unknown (no range check, no publishers created ahead)
    comm_mode: ""         # empty: the mode recorded in the policy file
    request_timeout_s: 2.0
    reply_timeout_s: 2.0
    connect_timeout_s: 6.0  # waits go on this long for a neighbour not yet connected
    best_effort: false
    publish_markers: false
    resolution: 1.0
    publish_goal_pose: false
    inject_drop_rate: 0.0
    inject_delay_s: 0.0
    inject_seed: 0
    inbox_readers: 1
    shield: none          # distributed: agree on the move with the neighbours before acting
    shield_stall_steps: 8
    shield_rescue_after: 24
    shield_rescue_steps: 16
    shield_flood_rounds: 2
    shield_commit_depth: 16
    shield_timeout_s: 1.0   # bounded wait of each shield round
    executor: events
dcc_fake_robots:
  ros__parameters:
    num_agents: 8
    speed: 4.0            # metres per second
    noise_std: 0.05       # metres, on every reported pose
    rate_hz: 30.0
    seed: 0
    pose_type: pose_stamped
    pose_topic: pose
    stuck_ids: [-1]       # robots that never move; -1: none
    executor: events
