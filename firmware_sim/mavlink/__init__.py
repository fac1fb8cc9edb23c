"""MAVLink 2 for the fleet: pure packets, frame conversions, a simulated PX4 and an offboard client.

- :mod:`firmware_sim.mavlink.packets`: pure builders and parsers of every message sent or received
  (``common`` dialect), tested byte for byte against golden files.
- :mod:`firmware_sim.mavlink.frames`: pure ENU <-> NED conversions and the thrust-to-attitude map.
- :mod:`firmware_sim.mavlink.signing`: MAVLink 2 signing (keys and key files, timestamps, signing
  and checking frames with replay protection), pure but for reading and writing key files.
- :mod:`firmware_sim.mavlink.link`: the link plumbing every loop shares (open a pymavlink
  connection, drain it, encode and sign under one sender header, take only signed frames, pin
  a listening UDP link to one peer, wait until readable, count).
- :mod:`firmware_sim.mavlink.vehicle`: the simulated PX4-like autopilot (``fleet vehicle``): a
  state machine fed with messages and a clock, and a thin link loop around it.
- :mod:`firmware_sim.mavlink.offboard`: the bridge's MAVLink side, an offboard client that streams
  setpoints from any source ``setpoints(t) -> (pos, vel, acc) | None`` (ENU).

pymavlink picks MAVLink 1 or 2 from the ``MAVLINK20`` environment variable when ``mavutil`` is
first imported; this package sets it to ``"1"`` before importing pymavlink.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"
