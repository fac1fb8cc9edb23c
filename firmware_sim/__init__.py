"""Continuum Fleet: what flies.

This package holds everything a vehicle (or a simulated agent) needs on board, and never imports
the server stack (``service``), so the code that flies is the code the server certifies.  Its
modules fall in two groups by what they depend on:

- numpy-only (the standard library and numpy, nothing else; what a flight computer must run):
  :mod:`~firmware_sim.evaluator` (the onboard evaluator: map, time and reference position to a
  setpoint), :mod:`~firmware_sim.motion_map` (the map's value types), :mod:`~firmware_sim.profiles`
  (timing profiles), :mod:`~firmware_sim.leaders` (the leader form) and
  :mod:`~firmware_sim.vehicles` (vehicle models).  This package's own namespace re-exports only
  from these, so ``import firmware_sim`` loads numpy and nothing more.
- links, which add their transport's library: :mod:`~firmware_sim.wire` (the wire formats;
  cryptography, for Ed25519), :mod:`~firmware_sim.zlink` and :mod:`~firmware_sim.agent` (the Zenoh
  client and the agent loop; eclipse-zenoh and cryptography), :mod:`firmware_sim.mavlink` (MAVLink
  packets, the simulated autopilot and the offboard client; pymavlink) and
  :mod:`~firmware_sim.bridge` (the MAVLink bridge; all of these).

``tests/test_layering.py`` enforces both rules.
"""

from firmware_sim.evaluator import AffineState, affine_state, evaluate, evaluate_swarm
from firmware_sim.motion_map import BoxPose, MapFormatError, MotionMap, Phase
from firmware_sim.profiles import PROFILES, Cycloid, MinJerk, TimingProfile, get_profile

__all__ = [
    "PROFILES",
    "AffineState",
    "BoxPose",
    "Cycloid",
    "MapFormatError",
    "MinJerk",
    "MotionMap",
    "Phase",
    "TimingProfile",
    "affine_state",
    "evaluate",
    "evaluate_swarm",
    "get_profile",
]
