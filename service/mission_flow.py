"""Mission steps that join the store and the publisher, shared by the API's routes and the
checker's reaction policy (which aborts on its own): no HTTP here, and no status codes.

- :func:`land_after_abort`: after an abort's certified stop, a 3-D fleet lands vertically on a
  certified map (:func:`service.landing.landing_plan`), published as the mission's next plan
  version once the swarm rests; a 2-D fleet, or one whose landing cannot be certified, holds
  where the stop left it, and the reasons say why.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from service.errors import Reason, ScenarioError
from service.scenario import DEFAULT_CAPS, ScenarioCaps

log = logging.getLogger("continuum_fleet.mission_flow")


def land_after_abort(
    store: Any,
    publisher: Any,
    mission_id: str,
    *,
    clock: Callable[[], float],
    lead_s: float,
    caps: ScenarioCaps = DEFAULT_CAPS,
) -> tuple[dict[str, Any] | None, list[Reason]]:
    """Publish the certified landing of an aborted 3-D mission, if it has a published stop.

    store: the mission store; publisher: the map publisher (``publish``, ``served_map``);
    clock: Unix time, s; lead_s: the landing's t = 0 is at least this far after now (and not
    before the swarm rests), s.  Returns (the landing: ``start_unix_s``, ``duration_s``,
    ``plan_version``, ``landed_pose``; or None) and the reasons there is none (empty for a 2-D
    mission, which simply holds).
    """
    from service.landing import landing_plan
    from service.pipeline import plan_document_of, unsafe_reasons

    rec = store.get(mission_id)
    stop = (rec.publication or {}).get("stop")
    if rec.dim != 3 or rec.state != "aborted" or stop is None or publisher is None:
        return None, []
    if "landing" in (rec.publication or {}):
        return rec.publication["landing"], []
    try:
        p = landing_plan(store.plan(mission_id).to_json_dict(), float(stop["t_h_s"]), caps=caps)
    except ScenarioError as exc:
        return None, list(exc.reasons)
    if not p.certificate.ok:
        return None, [
            Reason("landing", f"the vertical landing is not certified: {r.message}", r.fix)
            for r in unsafe_reasons(p.certificate)
        ]
    doc = plan_document_of(p)
    start = max(float(stop["t_rest_unix_s"]), clock() + lead_s)
    reaction = (rec.publication or {}).get("reaction")
    served_map = getattr(publisher, "served_map", None)
    rec = store.land(
        mission_id,
        doc,
        start,
        publish=lambda plan, t0: publisher.publish(mission_id, plan, t0, reaction=reaction),
        served=None if served_map is None else (lambda: served_map(mission_id)),
    )
    landing = dict(rec.publication["landing"])
    landing |= {"duration_s": doc.duration_s, "landed_pose": p.motion_map.final_pose.to_dict()}
    log.info(
        "mission %s: certified landing published, t = 0 at %.3f, %.3f s",
        mission_id,
        start,
        doc.duration_s,
    )
    return landing, []
