"""A second Ray node on this machine, on 127.0.0.1 only, for the multi-node tests.

    python -m tests.ray_node HEAD_ADDRESS TEMP_DIR CPUS

``ray start --address`` would do, but Ray's CLI refuses a worker node in its loopback-only mode
(the switch ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``) and, without that mode, resolves 127.0.0.1
to the machine's outward address and listens on every interface. So this starts the node as
``ray start --address`` does inside (and as Ray's own ``ray.cluster_utils`` does for its tests):
one raylet with its own resources (``CPUS`` CPUs and a ``second_node`` resource) joined to the
head. It prints the node id when the node is up, then waits; SIGTERM (or SIGINT) stops the node
and every process it started.
"""

from __future__ import annotations

import os
import signal
import sys
import time


def main(argv: list[str]) -> None:
    address, temp_dir, cpus = argv[0], argv[1], int(argv[2])
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # before ray is imported
    from ray._private.node import Node
    from ray._private.parameter import RayParams

    params = RayParams(gcs_address=address, node_ip_address="127.0.0.1", num_cpus=cpus,
                       num_gpus=0, resources={"second_node": 1.0}, temp_dir=temp_dir,
                       include_log_monitor=False, node_manager_port=0,
                       min_worker_port=0, max_worker_port=0)
    params.dashboard_agent_listen_port = None  # a free one (the head's agent has the default)
    node = Node(params, head=False, shutdown_at_exit=True, spawn_reaper=True)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # exit runs the node's atexit stop
    print(node.node_id, flush=True)
    while True:
        time.sleep(3600)


if __name__ == "__main__":
    main(sys.argv[1:])
