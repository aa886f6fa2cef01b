"""Secret key files: hexadecimal text, readable by the owner only.

One reader for the swarm's bus key (:func:`comms.buskey.read_key_file`) and the ground-station
signing key (:func:`comms.gcs.read_gcs_key_file`): each checks only the length it needs.
"""

from __future__ import annotations

import stat
from pathlib import Path

from flightstack.errors import ConfigError


def read_hex_key(path: str | Path, key: str) -> bytes:
    """The bytes of the key file ``path``: hexadecimal text, surrounding whitespace ignored,
    a regular file of mode 0600 (no group/others bits). Raises `ConfigError` (``key`` names the
    setting, e.g. ``bus_key``) if it is missing, unreadable, not a regular file, open to group or
    others, or not hex."""
    p = Path(path)
    try:
        st = p.stat()
        text = p.read_text(encoding="ascii")
    except FileNotFoundError:
        raise ConfigError(str(p), key, str(p), "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(p), key, str(p), f"cannot read it: {exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(str(p), key, str(p), "not a regular file")
    if st.st_mode & 0o077:
        raise ConfigError(str(p), key, str(p),
                          f"mode {stat.S_IMODE(st.st_mode):04o} lets group/others read or write "
                          f"it (chmod 600 it)")
    try:
        return bytes.fromhex(text.strip())
    except ValueError:
        raise ConfigError(str(p), key, str(p), "not hexadecimal text") from None
