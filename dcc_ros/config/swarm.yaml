# Example parameter file (ros2 conventions). `dcc-swarm` writes its own per run into --out.
dcc_sim:
  ros__parameters:
    map_size: 20
    num_agents: 8
    seed: 0
    density: 0.3
    max_steps: 0          # 0: by size, 256 up to 40x40, 386 up to 80x80 (the paper's), more beyond
    step_deadline_s: 10.0
    lost_after_steps: 2
    resolution: 1.0       # metres per cell of the OccupancyGrid
    origin_x: 0.0         # metres: the map frame's point at cell (0, 0)'s corner
    origin_y: 0.0
    instance_file: ""     # .npz of grid, starts, goals (dcc-swarm --map writes one); else test_set or random
    executor: events      # every node: events (rclpy's C++ EventsExecutor) or single (SingleThreadedExecutor)
dcc_monitor:
  ros__parameters:
    num_agents: 8
    out_dir: out/monitor
    executor: events
/**:
  ros__parameters:
    policy: models/dcc_policy.pt
    num_agents: 8
    comm_mode: ""         # empty: the mode recorded in the policy file
    request_timeout_s: 2.0
    reply_timeout_s: 2.0
    executor: events
