"""The robot-operator transport: Zenoh peers on TCP, configured by endpoint, no scouting.

Zenoh is the engine a deployment already runs between a robot and its operator station (and it
bridges to ROS 2 with zenoh-bridge-ros2dds). Both sides are peers; the robot *listens* on an
endpoint (``tcp/0.0.0.0:7447``), the operator *connects* to it; multicast and gossip scouting are
off, so nothing is discovered or sent that the endpoints do not name. Key expressions, under
``keizoku/<robot name>/``:

* ``cmd``: operator -> robot, signed command envelopes (narrowband);
* ``nb``: robot -> operator, telemetry frames (narrowband);
* ``bb``: robot -> operator, clouds and images (broadband, in bursts).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable

_ENDPOINT = re.compile(r"^(tcp|tls|udp|quic)/[^\s:/]+(:\d{1,5})$|^(tcp|tls|udp|quic)/\[[0-9a-fA-F:]+\]:\d{1,5}$")


class EndpointError(ValueError):
    """A malformed endpoint; one line."""


def check_endpoint(endpoint: str) -> str:
    if not isinstance(endpoint, str) or not _ENDPOINT.match(endpoint.strip()):
        raise EndpointError(f"bad endpoint {endpoint!r}: expected like tcp/127.0.0.1:7447")
    return endpoint.strip()


def keys(robot: str = "robot") -> dict[str, str]:
    if not re.match(r"^[A-Za-z0-9_-]{1,32}$", robot):
        raise ValueError(f"bad robot name {robot!r}")
    return {k: f"keizoku/{robot}/{k}" for k in ("cmd", "nb", "bb")}


def open_session(listen: str | None = None, connect: str | None = None):
    """A Zenoh peer session listening on and/or connecting to endpoints, scouting off."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps([check_endpoint(listen)]))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps([check_endpoint(connect)]))
    try:
        return zenoh.open(cfg)
    except Exception as exc:  # zenoh.ZError: address in use, unreachable, ...
        raise EndpointError(f"cannot open the link on {listen or connect}: {str(exc).splitlines()[0]}") from None


def subscribe(session, key: str, on_bytes: Callable[[bytes], None]):
    return session.declare_subscriber(key, lambda sample: on_bytes(bytes(sample.payload.to_bytes())))
