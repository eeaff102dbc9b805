"""A dcc_ros node (through `dcc_ros.runtime.run_node`) whose one timer callback marks its start, works for a while,
publishes and marks its end; its `close` marks that it ran. Argument: the folder for the marks."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from rclpy.node import Node
from std_msgs.msg import Bool

from dcc_ros.runtime import run_node


class BusyNode(Node):
    def __init__(self, marks: Path) -> None:
        super().__init__("busy_node")
        self.marks = marks
        self.pub = self.create_publisher(Bool, "busy_node/done", 10)
        self.timer = self.create_timer(0.2, self.work)

    def work(self) -> None:
        self.timer.cancel()
        (self.marks / "started").touch()
        end = time.monotonic() + 2.0  # the test's signal arrives in here
        while time.monotonic() < end:
            pass
        self.pub.publish(Bool(data=True))
        (self.marks / "finished").touch()


def main(marks: str) -> int:
    return run_node("busy_node", lambda: BusyNode(Path(marks)), ["busy_node"],
                    close=lambda node: (node.marks / "closed").touch())


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
