"""Agent processes forked from one warm parent (a zygote), as `dcc-swarm --spawn fork` starts them.

An agent process that starts from scratch spends seconds of CPU importing torch and loading the TorchScript
policy, and keeps about 270 MiB of private memory for it (torch's operator tables, the deserialised module,
its warmed-up graphs). Forked from one parent that did that work once, every agent process shares those
pages copy-on-write and starts in a fraction of a second; its own memory is then mostly its DDS participant.

The zygote is multiprocessing's forkserver with this module preloaded: importing it in the forkserver
loads the policy named in `ZYGOTE_ENV` (JSON, set by the launcher) through `agent_node.load_agent_policy`,
which keeps it for the children, and freezes the garbage collector's view of it, so that collections in the
children do not write to (and so copy) the shared pages. Each child then runs `run_agent`: its own log, its
own environment, its own name, and `dcc_agent`'s `main`, whose `load_agent_policy` finds the policy loaded.
The forkserver holds no ROS context and no DDS participant: those are made after the fork, per child.
"""

from __future__ import annotations

import gc
import importlib
import json
import os
import signal
import sys

from .lifetime import die_with_parent, set_process_name

ZYGOTE_ENV = "DCC_ZYGOTE_POLICY"
# Every forked child first runs the launcher's main module again (multiprocessing's `prepare`): the `dcc-swarm`
# script imports the swarm CLI, whose imports cost a child about 0.1 s of CPU unless they are here already.
LAUNCHER_IMPORTS = ("argparse", "secrets", "yaml", "dcc_core.planning.shield", "dcc_core.planning.distributed_shield",
                    "dcc_core.policy.protocol", "dcc_ros.params", "dcc_ros.progress", "dcc_ros.runtime",
                    "dcc_ros.transport")

preload_error: str | None = None


def _preload_from_env() -> None:
    """In the forkserver: load and warm up the policy once (any failure is left for the child to report)."""
    global preload_error
    spec = os.environ.get(ZYGOTE_ENV)
    if not spec:
        return
    for name in LAUNCHER_IMPORTS:
        importlib.import_module(name)
    try:
        from .agent_node import load_agent_policy

        cfg = json.loads(spec)
        load_agent_policy(cfg["policy"], cfg.get("shared_weights_dir", ""), cfg.get("comm_mode", ""))
        _load_type_supports()
    except Exception as err:  # noqa: BLE001 - the child loads the policy itself and reports the error
        preload_error = f"{type(err).__name__}: {err}"
    gc.freeze()  # everything allocated so far stays out of the children's collections


def _load_type_supports() -> None:
    """Load the C type support of every message an agent uses (a shared library each), once for all children."""
    from dcc_msgs.msg import Action, Observation, Reply, Request
    from geometry_msgs.msg import PoseArray, PoseStamped
    from rcl_interfaces.msg import Log, ParameterEvent
    from rclpy.type_support import check_for_type_support
    from std_msgs.msg import Bool
    from visualization_msgs.msg import MarkerArray

    for msg_type in (Action, Observation, Reply, Request, PoseArray, PoseStamped, Log, ParameterEvent, Bool,
                     MarkerArray):
        check_for_type_support(msg_type)


def _release_forkserver_liveness() -> None:
    """Close this child's copy of the launcher's end of the forkserver's liveness pipe.

    multiprocessing hands every forked child that write end; while any child holds it, the forkserver never reads
    EOF when the launcher dies (SIGKILL), so it never exits, and its children's parent-death signal never fires:
    a killed launcher left every agent running. Without it, the forkserver exits with the launcher."""
    from multiprocessing import forkserver

    fd = getattr(forkserver._forkserver, "_forkserver_alive_fd", None)
    if fd is not None:
        try:
            os.close(fd)
        except OSError:
            pass
        forkserver._forkserver._forkserver_alive_fd = None


def run_agent(argv: list[str], env: dict[str, str], log_path: str, name: str) -> None:
    """The forked child: log to `log_path`, take `env`, die with the forkserver, then `dcc_agent` main."""
    fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout.reconfigure(line_buffering=True)
    sys.stderr.reconfigure(line_buffering=True)
    die_with_parent(signal.SIGTERM)  # the forkserver dies with the launcher; its children follow
    _release_forkserver_liveness()
    set_process_name(name)  # `ps -o comm` / psutil name(): which agent this is
    os.setpgrp()
    os.environ.clear()
    os.environ.update(env)  # ROS_DOMAIN_ID, discovery, the swarm key: read by rcl at init, after this
    # argv[0]: the module hosting the agents (dcc_agent's, or a benchmark's), as `python -m` would run it.
    sys.exit(importlib.import_module(argv[0]).main(argv))


_preload_from_env()
