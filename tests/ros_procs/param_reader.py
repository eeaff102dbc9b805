"""Print, as one JSON object, every parameter of the named nodes, read through their parameter services."""

from __future__ import annotations

import array
import json
import sys

import rclpy
from rcl_interfaces.srv import GetParameters, ListParameters
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python


def call(node: Node, client: rclpy.client.Client, request: object, timeout_s: float) -> object:
    if not client.wait_for_service(timeout_sec=timeout_s):
        raise TimeoutError(f"{client.srv_name} did not appear within {timeout_s} s")
    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout_s)
    if future.result() is None:
        raise TimeoutError(f"{client.srv_name} did not answer within {timeout_s} s")
    return future.result()


def main(names: list[str], timeout_s: float = 120.0) -> int:
    rclpy.init()
    node = rclpy.create_node("param_reader")
    found: dict[str, dict] = {}
    try:
        for name in names:
            listed = call(node, node.create_client(ListParameters, f"/{name}/list_parameters"),
                          ListParameters.Request(), timeout_s).result.names
            values = call(node, node.create_client(GetParameters, f"/{name}/get_parameters"),
                          GetParameters.Request(names=list(listed)), timeout_s).values
            found[name] = {}
            for key, value in zip(listed, values, strict=True):
                python = parameter_value_to_python(value)
                found[name][key] = list(python) if isinstance(python, array.array | list | tuple) else python
    except TimeoutError as err:
        print(err, file=sys.stderr)
        return 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    print(json.dumps(found))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
