"""The swarm's bus key file: read (`read_key_file`) and create (`write_key_file`).

File I/O only (no Zenoh): ``flightstack run`` writes ``<out>/bus.key`` and every vehicle
process reads it; the key tags and verifies every bus frame (:class:`comms.busframe.BusKey`,
docs/security.md).
"""

from __future__ import annotations

import os
from pathlib import Path

from comms.busframe import KEY_BYTES, KEY_MIN_BYTES, BusKey
from flightstack.errors import ConfigError
from flightstack.keyfile import read_hex_key


def read_key_file(path: str | Path) -> BusKey:
    """The swarm key in ``path``: hexadecimal text (>= 32 hex digits = 16 bytes; `run` writes
    64), surrounding whitespace ignored. Raises `ConfigError` naming the file if it is missing,
    not hex, too short, or readable or writable by group or others (``chmod 600 FILE``)."""
    p = Path(path)
    raw = read_hex_key(p, "bus_key")
    if len(raw) < KEY_MIN_BYTES:
        raise ConfigError(str(p), "bus_key", str(p),
                          f"{len(raw)} bytes; a key is at least {KEY_MIN_BYTES} bytes "
                          f"({2 * KEY_MIN_BYTES} hex digits)")
    return BusKey(raw)


def write_key_file(path: str | Path) -> BusKey:
    """Create ``path`` (must not exist) holding a fresh random 32-byte key as 64 hex digits,
    mode 0600 from its creation on; return the key."""
    raw = os.urandom(KEY_BYTES)
    fd = os.open(str(path), os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as fh:
        fh.write(raw.hex() + "\n")
    return BusKey(raw)
