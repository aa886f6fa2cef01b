"""Zenoh session configs of the neighbour bus (the transport is `comms.bus`).

`loopback_peer_config` (the embedded default: a peer mesh on 127.0.0.1 only), `client_config`
and `router_config` (a swarm through `flightstack router`), and `config_from_file` (a user's
json5 file, e.g. to span machines). They build ``zenoh.Config`` values and open nothing.
"""

from __future__ import annotations

import json
from pathlib import Path

import zenoh

from flightstack.errors import ConfigError

#: Reconnection policy for explicit `connect` endpoints (zenoh 1.10): retry forever in the
#: background (`timeout_ms: -1`; 0 would mean "try once, never retry"), never abort the open
#: (`exit_on_failure: false`), first retry after 100 ms, backing off x1.5 up to 1 s. Zenoh's own
#: default backs off 1 s -> 4 s, which makes a peer that starts early wait seconds for a late one.
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 1.5}


def _insert(cfg: zenoh.Config, key: str, value: object) -> None:
    cfg.insert_json5(key, json.dumps(value))


def _endpoint(port: int) -> str:
    if not 1 <= port <= 65535:
        raise ValueError(f"port {port} out of range 1..65535")
    return f"tcp/127.0.0.1:{port}"


def loopback_peer_config(vehicle_id: int, n_vehicles: int, base_port: int = 7450) -> zenoh.Config:
    """The embedded default: peer ``vehicle_id`` of a full mesh of ``n_vehicles`` on 127.0.0.1.

    Listens on tcp/127.0.0.1:(base_port + vehicle_id) and connects to every other vehicle's
    tcp/127.0.0.1:(base_port + j); multicast scouting is off, so nothing leaves loopback. Peers
    may start in any order: connects to endpoints not yet listening are retried in the
    background (`CONNECT_RETRY`), and the first of two peers to listen is reached immediately by
    the second one's own connect.
    """
    if not 0 <= vehicle_id < n_vehicles:
        raise ValueError(f"vehicle_id {vehicle_id} not in 0..{n_vehicles - 1}")
    cfg = zenoh.Config()
    _insert(cfg, "mode", "peer")
    _insert(cfg, "scouting/multicast/enabled", False)
    # No start-up scouting pause: readiness is established by Bus.wait_peers, not by a delay.
    _insert(cfg, "scouting/delay", 0)
    _insert(cfg, "listen/endpoints", [_endpoint(base_port + vehicle_id)])
    # A port already taken must fail the open loudly rather than leave a deaf peer.
    _insert(cfg, "listen/exit_on_failure", True)
    others = [_endpoint(base_port + j) for j in range(n_vehicles) if j != vehicle_id]
    _insert(cfg, "connect/endpoints", others)
    _insert(cfg, "connect/timeout_ms", -1)
    _insert(cfg, "connect/exit_on_failure", False)
    _insert(cfg, "connect/retry", CONNECT_RETRY)
    return cfg


def client_config(router_endpoint: str = "tcp/127.0.0.1:7447") -> zenoh.Config:
    """A client of the router at ``router_endpoint`` (multicast scouting off).

    The client retries the router forever in the background, so it may start before the router.
    """
    cfg = zenoh.Config()
    _insert(cfg, "mode", "client")
    _insert(cfg, "scouting/multicast/enabled", False)
    _insert(cfg, "connect/endpoints", [router_endpoint])
    _insert(cfg, "connect/timeout_ms", -1)
    _insert(cfg, "connect/exit_on_failure", False)
    _insert(cfg, "connect/retry", CONNECT_RETRY)
    return cfg


def router_config(listen_endpoint: str = "tcp/127.0.0.1:7447") -> zenoh.Config:
    """A router listening on ``listen_endpoint`` only (multicast scouting off)."""
    cfg = zenoh.Config()
    _insert(cfg, "mode", "router")
    _insert(cfg, "scouting/multicast/enabled", False)
    _insert(cfg, "listen/endpoints", [listen_endpoint])
    _insert(cfg, "listen/exit_on_failure", True)
    return cfg


def config_from_file(path: str | Path) -> zenoh.Config:
    """Load a user's Zenoh json5 config; raises `ConfigError` naming the file on any problem.

    The file is used as written, with one safety default: if it leaves
    ``scouting/multicast/enabled`` unset, it is set to false (Zenoh's own default would scout
    224.0.0.224 on every interface). Set it to true in the file to scout on purpose.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(str(p), "zenoh_config", str(p), "no such file")
    try:
        cfg = zenoh.Config.from_file(str(p))
    except zenoh.ZError as exc:
        reason = str(exc).split(" at /", 1)[0].strip()
        raise ConfigError(
            str(p), "zenoh_config", str(p), f"not a valid Zenoh config: {reason}"
        ) from None
    if json.loads(cfg.get_json("scouting/multicast/enabled")) is None:
        _insert(cfg, "scouting/multicast/enabled", False)
    return cfg
