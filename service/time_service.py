"""The server's time queryable: the fleet's one clock.

Every agent and bridge asks ``fleet/<fleet>/time`` what time it is on the server and estimates
its own clock's offset from the answer (NTP-style, round trip / 2: :mod:`firmware_sim.clock`).
The answer is one strict message, ``{"t_unix_s": <server clock, s since the Unix epoch>}``
(:func:`firmware_sim.wire.build_time_reply`), read from the clock at the moment the query is
handled, so the time between the reading and the reply is part of the agent's measured round
trip, never hidden from it.

:func:`declare_time_queryable` is called once on the server's Zenoh session (the hosted router
or the client session to external routers).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import zenoh

from firmware_sim import wire

log = logging.getLogger("continuum_fleet.time")


def declare_time_queryable(
    session: zenoh.Session, fleet: str, clock: Callable[[], float] = time.time
) -> Any:
    """Declare the fleet's time queryable on session; returns the queryable (undeclare it, or
    close the session, to stop answering).

    session: an open Zenoh session (router or client).
    fleet: the fleet name (one key-expression chunk).
    clock: the server's wall clock, s since the Unix epoch.
    """
    key = wire.time_key(fleet)

    def on_query(query: zenoh.Query) -> None:
        try:
            query.reply(key, wire.build_time_reply(clock()))
        except (zenoh.ZError, wire.WireFormatError) as exc:
            # a query whose asker left, or a clock that returned nonsense: nothing to answer
            log.warning("time query on %s not answered: %s", key, exc)

    queryable = session.declare_queryable(key, on_query)
    log.info("time service on %s", key)
    return queryable
