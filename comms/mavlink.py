"""The MAVLink dialect of every link, chosen once: MAVLink 2, ``ardupilotmega``.

``ardupilotmega`` includes ``common`` and adds OBSTACLE_DISTANCE_3D (id 11037), which the HIL
link carries (docs/architecture.md "Processes"). pymavlink picks MAVLink 1 or 2 from the
environment variable ``MAVLINK20`` when its modules are imported, so this module sets it before
importing the dialect; every module of the project takes the dialect from here
(``from comms.mavlink import mav``). Code that uses pymavlink's own client objects
(``mavutil.mavlink_connection``) imports this module before ``pymavlink.mavutil`` so that they
speak MAVLink 2 too.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mav  # noqa: E402 - after MAVLINK20

__all__ = ["mav"]
