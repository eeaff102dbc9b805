"""Benchmark and test tools over the swarm's messages; no node imports them.

`rclpy_codec`: the messages as rclpy objects (the path `dcc_ros.wire` replaces) and the signed fields rebuilt from
them, an independent check of `wire`'s layout; `floor`: agents that replay a recorded run without the policy.
"""
