"""The case study planned with brakes, and signed envelopes of it: shared by the stop tests of
the agent, the bridge and the checker."""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from firmware_sim import wire, zlink
from firmware_sim.motion_map import MotionMap

ROOT = Path(__file__).resolve().parents[2]
KEY = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))
FLEET = "t"
MISSION = "m1"
LEG_2 = 2
"""Index of the phase named ``leg 2``."""


@dataclass(frozen=True)
class CaseStudy:
    doc: object
    """The plan document (service.schemas.plan.PlanDocument)."""
    motion_map: MotionMap
    X: np.ndarray
    """Reference positions, m, shape (N, dim)."""

    @property
    def peak_of_leg_2_s(self) -> float:
        """Leg 2's peak path rate (its cycloid's middle), s of mission time."""
        ph = self.motion_map.phases[LEG_2]
        return ph.t0_s + 0.5 * ph.duration_s


@functools.cache
def case_study(example: str = "paper_case_study") -> CaseStudy:
    """examples/<example>.json planned with brakes (``paper_case_study_3d``: the 3-D one)."""
    from service.commands.common import reference_positions
    from service.pipeline import plan_document_of, plan_scenario

    raw = json.loads((ROOT / "examples" / f"{example}.json").read_text())
    doc = plan_document_of(plan_scenario(raw))
    assert doc.phases[LEG_2].name == "leg 2" and doc.stop is not None and doc.stop.ok
    m = MotionMap.from_dict(doc.motion_map.to_wire())
    return CaseStudy(doc, m, np.asarray(reference_positions(doc), dtype=float))


def map_bytes(
    start: float,
    until: float,
    version: int = 1,
    m: MotionMap | None = None,
    example: str = "paper_case_study",
) -> bytes:
    return wire.build_map_envelope(
        case_study(example).motion_map if m is None else m,
        fleet=FLEET,
        mission_id=MISSION,
        plan_version=version,
        start_time_unix_s=start,
        valid_until_unix_s=until,
        private_key=KEY,
    )


def stop_bytes(t_h: float, *, version: int = 2, stops: int = 1, kind: str = "pause") -> bytes:
    return wire.build_stop_envelope(
        kind=kind,
        fleet=FLEET,
        mission_id=MISSION,
        plan_version=version,
        stops_plan_version=stops,
        t_h_s=t_h,
        issued_unix_s=0.0,
        private_key=KEY,
    )


def received(*payloads: bytes) -> zlink.VerifiedMap:
    """What a MapReceiver holds after these envelopes, in order (each must be accepted)."""
    r = zlink.MapReceiver(None, FLEET, KEY.public_key())
    for p in payloads:
        got = r.offer(p)
        assert isinstance(got, zlink.VerifiedMap), got
    vm = r.current()
    assert vm is not None
    return vm
