"""Under mTLS and the router's access control (mainframe/acl.py) the bridge is an operator: with the
operator certificate its ``/udssc/fleet/estop`` service reaches a car's session."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import zenoh
from ros2_helpers import call_trigger, free_port
from std_srvs.srv import Trigger

from mainframe.config import RouterConfig
from mainframe.pki import files_for, init_ca, issue
from mainframe.ros2 import names
from mainframe.ros2.bridge import Ros2Bridge
from mainframe.router import client_config, open_router, security_from_pki, wait_matching
from protocol import zenoh_v1 as z
from protocol.citymap import load_map


def test_bridge_estop_as_operator_under_mtls(tmp_path: Path, probe: Any) -> None:
    init_ca(tmp_path)
    issue(tmp_path, ["mainframe", "operator", "m1"])
    endpoint = f"tls/localhost:{free_port()}"
    router = open_router(RouterConfig(listen=(endpoint,)), security_from_pki(tmp_path, cars=("m1",)))
    got: list[z.FleetCommand] = []
    cond = threading.Condition()

    def on_cmd(sample: Any) -> None:
        cmd = z.DecodeStats().decode(z.FleetCommand, sample.payload.to_bytes())
        if cmd is not None:
            with cond:
                got.append(cmd)
                cond.notify_all()

    try:
        with zenoh.open(client_config([endpoint], tls=files_for(tmp_path, "m1"))) as car, \
                zenoh.open(client_config([endpoint], tls=files_for(tmp_path, "operator"))) as operator:
            sub = car.declare_subscriber(z.key_fleet_cmd(None), on_cmd)
            pub = operator.declare_publisher(z.key_fleet_cmd(None))  # the car's subscription reached the operator
            assert wait_matching(pub, 10)
            pub.undeclare()
            with Ros2Bridge(operator, load_map("merge")):
                client = probe.node.create_client(Trigger, names.service_fleet("estop"))
                assert client.wait_for_service(timeout_sec=30)
                response = call_trigger(client, Trigger.Request())
                assert response.success, response.message
                with cond:
                    assert cond.wait_for(lambda: any(c.cmd == "estop" for c in got), 10), got
            sub.undeclare()
    finally:
        router.close()
