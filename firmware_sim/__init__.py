"""Continuum Fleet: what flies.

This package holds everything a vehicle (or a simulated agent) needs on board: the motion map's
value types, the timing profiles and the onboard evaluator that turns (map, time, reference
position) into a setpoint.  It depends on numpy at most and never imports the server stack
(``service``), so the code that flies is the code the server certifies.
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
