"""The loopback ports of a run, the instance offset, and the checks ``flightstack run`` makes first.

A run of N vehicles binds: HIL TCP ``hil_base_port + i`` (the SITL), GCS UDP ``gcs_base_port + i``
(each vehicle), the Zenoh bus TCP ``bus_base_port + i`` (peer mode) or ``router_port`` (router
mode). ``--instance K`` adds ``INSTANCE_STRIDE * K`` to every one of them (as PX4's ``-i`` and
ArduPilot's ``-I`` do), so two runs with different instances fly side by side on one machine.
Before anything starts, ``run`` checks that the ports are in range, mutually distinct (else the
scenario is refused, exit 2) and free (else exit 1 naming the port and its user).

Vehicle i dials the SITL's port ``hil_base_port + i`` unless ``FLIGHTSTACK_HIL_DIAL_BASE_PORT``
(:data:`HIL_DIAL_ENV`) names another base: then it dials that base + i (no instance offset added)
while the SITL still listens on its own -- room for a relay between them (bench/fuzz_soak.py).
"""

from __future__ import annotations

import dataclasses
import errno
import os
import socket
from typing import NamedTuple

from flightstack.errors import ConfigError

#: Port offset of one instance (``--instance K`` adds ``INSTANCE_STRIDE * K``).
INSTANCE_STRIDE = 100

#: Highest instance accepted on the command line.
MAX_INSTANCE = 400

#: Environment variable: the base of the HIL TCP ports the vehicles dial (default: the SITL's
#: ``firmware.hil_base_port``); ``flightstack run`` passes its environment on to them.
HIL_DIAL_ENV = "FLIGHTSTACK_HIL_DIAL_BASE_PORT"


class Port(NamedTuple):
    proto: str      # "tcp" or "udp"
    port: int
    what: str       # e.g. "HIL TCP of vehicle 0"
    key: str        # the scenario key it derives from, e.g. "firmware.hil_base_port"


def with_instance(scn, instance: int):
    """``scn`` with every port of ``[firmware]`` moved by ``INSTANCE_STRIDE * instance``."""
    if not instance:
        return scn
    fw = scn.firmware
    off = INSTANCE_STRIDE * int(instance)
    moved = dataclasses.replace(fw, hil_base_port=fw.hil_base_port + off,
                                gcs_base_port=fw.gcs_base_port + off,
                                bus_base_port=fw.bus_base_port + off,
                                router_port=fw.router_port + off)
    return dataclasses.replace(scn, firmware=moved)


def hil_dial_port(scn, vehicle_id: int, environ=None) -> int:
    """The HIL TCP port vehicle ``vehicle_id`` connects to: ``$FLIGHTSTACK_HIL_DIAL_BASE_PORT + i``
    when set, else ``firmware.hil_base_port + i``. Raises ConfigError for a value that is not an
    integer or puts the port outside 1024..65535."""
    env = os.environ if environ is None else environ
    raw = env.get(HIL_DIAL_ENV, "").strip()
    if not raw:
        return scn.firmware.hil_base_port + vehicle_id
    try:
        base = int(raw)
    except ValueError:
        raise ConfigError("environment", HIL_DIAL_ENV, raw, "must be an integer port") from None
    if not 1024 <= base + vehicle_id <= 65535:
        raise ConfigError("environment", HIL_DIAL_ENV, raw,
                          f"vehicle {vehicle_id} would dial port {base + vehicle_id}, outside "
                          "1024..65535")
    return base + vehicle_id


def run_ports(scn, bus_mode: str) -> list[Port]:
    """Every port a run of ``scn`` binds on 127.0.0.1."""
    fw = scn.firmware
    n = len(scn.vehicles.mass_kg)
    ports = [Port("tcp", fw.hil_base_port + i, f"HIL TCP of vehicle {i}", "firmware.hil_base_port")
             for i in range(n)]
    ports += [Port("udp", fw.gcs_base_port + i, f"GCS UDP of vehicle {i}",
                   "firmware.gcs_base_port") for i in range(n)]
    if bus_mode == "router":
        ports.append(Port("tcp", fw.router_port, "Zenoh router TCP", "firmware.router_port"))
    else:
        ports += [Port("tcp", fw.bus_base_port + i, f"Zenoh bus TCP of vehicle {i}",
                       "firmware.bus_base_port") for i in range(n)]
    return ports


def check_distinct(scn, bus_mode: str, instance: int = 0) -> list[Port]:
    """Raise ConfigError when two of the run's ports coincide (TCP and UDP apart) or leave
    1024..65535; return the ports."""
    ports = run_ports(scn, bus_mode)
    seen: dict[tuple[str, int], Port] = {}
    inst = f" (with --instance {instance})" if instance else ""
    for p in ports:
        if not 1024 <= p.port <= 65535:
            raise ConfigError(scn.path, p.key, getattr(scn.firmware, p.key.split(".")[1]),
                              f"{p.what} would be port {p.port}{inst}, outside 1024..65535")
        other = seen.get((p.proto, p.port))
        if other is not None:
            raise ConfigError(scn.path, p.key, getattr(scn.firmware, p.key.split(".")[1]),
                              f"{p.what} is port {p.port}{inst}, the same as the "
                              f"{other.what} ({other.key}); the ports of a run must differ")
        seen[(p.proto, p.port)] = p
    return ports


def busy_port(ports: list[Port]) -> tuple[Port, str] | None:
    """The first port that cannot be bound on 127.0.0.1 now, with the reason; None if all free.

    TCP is tried with SO_REUSEADDR, as the SITL binds: a port in TIME_WAIT counts as free, one
    that is listening does not.
    """
    for p in ports:
        kind = socket.SOCK_STREAM if p.proto == "tcp" else socket.SOCK_DGRAM
        with socket.socket(socket.AF_INET, kind) as s:
            if p.proto == "tcp":
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", p.port))
            except OSError as exc:
                why = ("in use" if exc.errno == errno.EADDRINUSE
                       else exc.strerror or str(exc))
                return p, why
    return None
