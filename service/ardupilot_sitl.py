"""ArduCopter SITL: find the real ArduPilot copter firmware, start N instances, stop them (tests
and ``fleet demo --ardupilot`` share this; ``tests/ardupilot.py`` adds the tests' skip-or-fail
rule, as ``tests/px4.py`` does for PX4).

The binary is the setting ``FLEET_ARDUPILOT_SITL`` (an environment variable: the path of
ArduPilot's ``arducopter`` built for SITL), by default ``../shared/ardupilot-sitl/bin/arducopter``
relative to the repository root; its parameter defaults are ``copter.parm`` beside ``bin/``
(ArduPilot's default SITL copter parameters).  Where there is no binary, :func:`find_ardupilot`
says why.

Each instance ``i`` runs in its own working directory (it writes ``eeprom.bin`` and logs there,
wiped at start: ``-w``) as ``arducopter --model +:frame.json --speedup 1 --defaults
copter.parm,fleet.parm -I<i> --sysid <i + 1> -w --serial1 udpclient:127.0.0.1:<api_port>``
(the airframe :data:`FRAME`, the parameters :data:`EXTRA_PARAMS`).  Its links:

- SERIAL0, TCP 5760 + 10 i: ArduPilot's channel 0, the one it treats as secure (USB on a board;
  it accepts unsigned frames there, always).  The vehicle boots only once a client is connected
  here; this module is that client while it starts the instance: it loads the signing key
  (SETUP_SIGNING, when one is given), watches for readiness, then closes it.
- SERIAL1, the flight link: it sends to a UDP port on 127.0.0.1 where the bridge listens
  (``udpin:127.0.0.1:<api_port>``), so the flight link never listens on another address.  With
  a key loaded, ArduPilot signs every frame on it and ignores unsigned ones: only the fleet can
  use it (docs/mavlink.md, "Two autopilots").
- It also binds, on every address (it has no option to bind only loopback; nothing here
  connects to them but on 127.0.0.1), TCP 5760 + 10 i and 5763 + 10 i (SERIAL0, SERIAL2) and
  UDP 5501 + 10 i (RC input).

:func:`start_ardupilot` picks instance numbers no other run holds: a lock file per instance in
the temporary directory (``continuum-fleet-ardupilot-<i>.lock``, an advisory ``flock``) and
every one of those ports, and the API port, free at the moment of the pick.

An instance is ready when its estimator uses GPS: the STATUSTEXT ``EKF3 IMU0 is using GPS``,
read on SERIAL0 (where a companion HEARTBEAT is sent each second: ArduPilot sends texts only on
links it has heard from), about 40 s after start at speedup 1 (arming is refused with "Need
Position Estimate" until then).  With a key, it must also have signed what it sent since the
key.  :func:`start_ardupilot` waits for that, bounded (:data:`READY_TIMEOUT_S`), and, whatever
happens, stops every instance it started by its own process id: SIGTERM, then SIGKILL after
:data:`STOP_TIMEOUT_S`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, ClassVar

from service.errors import FleetError, Reason
from service.sitl_processes import claim_instance, stop_process

ROOT = Path(__file__).resolve().parents[1]
"""The repository's root."""

ENV_BINARY = "FLEET_ARDUPILOT_SITL"
"""The setting naming ArduCopter's SITL executable."""

ENV_REQUIRE = "FLEET_REQUIRE_ARDUPILOT"
"""The setting that turns a missing ArduPilot from a skip into a failure (``1``)."""

DEFAULT_BINARY = ROOT.parent / "shared" / "ardupilot-sitl" / "bin" / "arducopter"
"""Where the binary is looked for without the setting."""

READY_TEXT = "is using GPS"
"""The STATUSTEXT of an instance whose EKF3 uses GPS (``EKF3 IMU0 is using GPS``): armable."""

READY_TIMEOUT_S = 120.0
"""Longest wait for the instances to become ready, s (about 40 s each, side by side)."""

STOP_TIMEOUT_S = 5.0
"""Longest wait after SIGTERM before SIGKILL, s."""

MAX_INSTANCES = 20
"""Instance numbers 0..19."""

API_PORT_BASE = 14700
"""Instance i sends its SERIAL1 to 127.0.0.1:API_PORT_BASE + i (the bridge listens there)."""

FRAME = {"mass": 1.0, "hoverThrOut": 0.5}
"""The simulated airframe (ArduPilot SITL's frame model, ``--model +:<file>``; every other
value its default): 1 kg hovering at half throttle, a thrust-to-weight ratio of 2 (19.6 N),
the class of PX4 SITL's SIH quadrotor (1 kg, 20 N), so that a mixed fleet flies one plan."""

EXTRA_PARAMS = {"MOT_THST_HOVER": 0.5, "SERIAL1_PROTOCOL": 2}
"""Parameters set at boot beyond copter.parm (a second ``--defaults`` file): the hover throttle
the controller starts from is the frame's (it learns it in flight, MOT_HOVER_LEARN); the flight
link SERIAL1 speaks MAVLink 2 (signing needs it)."""

HOME = (47.397742, 8.545594, 488.0, 0.0)
"""Where every instance starts (latitude deg, longitude deg, altitude m AMSL, heading deg): PX4
SITL's default home, so that mixed fleets share one place (each vehicle's local frame is its own
home; the bridge anchors it to the plan)."""


@dataclass(frozen=True)
class ArduPilotBuild:
    """Where ArduCopter's SITL build is."""

    binary: Path
    """The ``arducopter`` executable."""
    defaults: Path
    """Its default parameters (``copter.parm`` beside ``bin/``)."""


def find_ardupilot() -> tuple[ArduPilotBuild | None, str]:
    """The build, or None and why not (the setting or the default path, and what is missing)."""
    setting = os.environ.get(ENV_BINARY, "").strip()
    binary = Path(setting) if setting else DEFAULT_BINARY
    where = f"{ENV_BINARY}={setting}" if setting else f"the default {binary}"
    if not binary.is_file() or not os.access(binary, os.X_OK):
        return None, (
            f"no ArduCopter SITL executable at {where}; set {ENV_BINARY} to ArduPilot's "
            "arducopter built with ./waf configure --board sitl && ./waf copter (README.md, "
            "'ArduCopter SITL')"
        )
    defaults = binary.parent.parent / "copter.parm"
    if not defaults.is_file():
        return None, f"no copter.parm beside {binary.parent} (ArduPilot's default SITL parameters)"
    return ArduPilotBuild(binary, defaults), ""


class ArduPilotUnavailableError(FleetError, RuntimeError):
    """ArduCopter SITL cannot be started here; the message says why."""


def need_ardupilot() -> ArduPilotBuild:
    """The build; raises :class:`ArduPilotUnavailableError` (saying why) without one."""
    build, why = find_ardupilot()
    if build is None:
        raise ArduPilotUnavailableError(Reason(ENV_BINARY, why, "see README.md, 'ArduCopter SITL'"))
    return build


@dataclass
class ArduPilotInstance:
    """One running ArduCopter SITL."""

    index: int
    """Its instance number i (ports + 10 i)."""
    workdir: Path
    """Its working directory."""
    process: subprocess.Popen[bytes]
    """Its process."""
    log_path: Path
    """Its console output."""
    api_port: int
    """The UDP port on 127.0.0.1 its SERIAL1, the flight link, sends to (the bridge's
    ``udpin``)."""
    signing_key: bytes | None = None
    """The MAVLink 2 signing key loaded into it (None: unsigned)."""
    ready_at_s: float | None = None
    """time.monotonic() when it said its EKF uses GPS (None before)."""
    texts: list[str] = field(default_factory=list)
    """Its STATUSTEXTs seen while waiting for it."""
    autopilot: ClassVar[str] = "ardupilot"
    """Its ``fleet bridge --autopilot`` dialect."""
    profile: ClassVar[str] = "ardupilot_sitl_quad"
    """The vehicle profile of its airframe (:data:`FRAME`)."""

    def armable_in_s(self) -> float:
        """How long until it can be armed, s: 0 once ready (its EKF uses GPS)."""
        return 0.0

    @property
    def system_id(self) -> int:
        """Its MAVLink system id (i + 1)."""
        return self.index + 1

    @property
    def url(self) -> str:
        """The pymavlink URL a bridge flies it over: ``udpin:127.0.0.1:<api_port>``."""
        return f"udpin:127.0.0.1:{self.api_port}"

    @property
    def serial0_port(self) -> int:
        """Its SERIAL0 TCP port (5760 + 10 i)."""
        return 5760 + 10 * self.index

    def log_text(self) -> str:
        """Its console output so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


def instance_ports(i: int) -> tuple[list[int], list[int]]:
    """(UDP, TCP) ports instance i binds or sends to."""
    return [5501 + 10 * i, API_PORT_BASE + i], [5760 + 10 * i, 5763 + 10 * i]


def _claim(i: int) -> IO[str] | None:
    """The instance's lock (held open) when no other run holds it and its ports are free."""
    udp, tcp = instance_ports(i)
    return claim_instance("ardupilot", i, udp, tcp)


def stop_instance(inst: ArduPilotInstance, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
    """Stop one instance by its own process id: SIGTERM, then SIGKILL after timeout_s (s)."""
    return stop_process(inst.process, timeout_s)


def _wait_ready(instances: list[ArduPilotInstance], timeout_s: float) -> None:
    """Wait until every instance said its EKF uses GPS (and, with a key, signs), on SERIAL0."""
    from firmware_sim.mavlink import packets as pk
    from firmware_sim.mavlink import signing as sg
    from firmware_sim.mavlink.link import Outbox, open_link

    keyed: dict[int, float] = {}  # instance -> when its SETUP_SIGNING was sent
    signed_seen: dict[int, bool] = {}

    deadline = time.monotonic() + timeout_s
    links: dict[int, object] = {}
    pending = list(instances)
    next_beat = 0.0
    try:
        while pending and time.monotonic() < deadline:
            beat = time.monotonic() >= next_beat
            if beat:
                next_beat = time.monotonic() + 1.0
            for inst in list(pending):
                if inst.process.poll() is not None or "PANIC" in inst.log_text():
                    raise ArduPilotUnavailableError(
                        f"ArduCopter instance {inst.index} stopped (status "
                        f"{inst.process.returncode}) before it was ready; its log ends:\n"
                        f"{inst.log_text()[-3000:]}"
                    )
                conn = links.get(inst.index)
                if conn is None:
                    try:
                        links[inst.index] = conn = open_link(
                            f"tcp:127.0.0.1:{inst.serial0_port}", 245, 190
                        )
                    except OSError:
                        continue  # SERIAL0 not listening yet
                out = Outbox(245, 190, conn.write)  # type: ignore[attr-defined]
                if beat:
                    # ArduPilot sends STATUSTEXT only on links it has heard from
                    out.send([pk.build_heartbeat_companion()])
                key = inst.signing_key
                if (
                    key is not None
                    and not signed_seen.get(inst.index, False)
                    and time.monotonic() - keyed.get(inst.index, -math.inf) > 2.0
                ):
                    # again every 2 s until what it sends is signed (early in its boot the
                    # first one may be lost)
                    stamp = sg.signing_timestamp(time.time())
                    out.send([pk.build_setup_signing(inst.system_id, 0, key, stamp)])
                    keyed[inst.index] = time.monotonic()
                for _ in range(200):
                    m = conn.recv_msg()  # type: ignore[attr-defined]
                    if m is None:
                        break
                    if (
                        key is not None
                        and time.monotonic() - keyed[inst.index] > 0.5
                        and m.get_type() != "BAD_DATA"
                    ):
                        signed = bool(m.get_header().incompat_flags & sg.IFLAG_SIGNED)
                        signed_seen[inst.index] = signed
                    if m.get_type() == "STATUSTEXT":
                        inst.texts.append(str(m.text))
                ready = any(READY_TEXT in t for t in inst.texts)
                if ready and (key is None or signed_seen.get(inst.index, False)):
                    inst.ready_at_s = time.monotonic()
                    pending.remove(inst)
            time.sleep(0.1)
    finally:
        for conn in links.values():
            with contextlib.suppress(Exception):
                conn.close()  # type: ignore[attr-defined]
    if pending:
        p = pending[0]
        unsigned = [q.index for q in pending if q.signing_key is not None
                    and not signed_seen.get(q.index, False)]  # fmt: skip
        raise ArduPilotUnavailableError(
            f"ArduCopter instances {[q.index for q in pending]} did not say '{READY_TEXT}' "
            f"within {timeout_s:g} s"
            + (f" (and {unsigned} did not sign after SETUP_SIGNING)" if unsigned else "")
            + f"; the first's last texts: {p.texts[-8:]}"
        )


@contextlib.contextmanager
def start_ardupilot(
    count: int,
    base_dir: Path,
    *,
    build: ArduPilotBuild | None = None,
    ready_timeout_s: float = READY_TIMEOUT_S,
    home: tuple[float, float, float, float] = HOME,
    first_index: int | None = None,
    signing_keys: list[bytes] | None = None,
) -> Iterator[list[ArduPilotInstance]]:
    """Start count ArduCopter SITL instances under base_dir, wait until each is armable, yield
    them; every instance started is stopped on exit, also when starting or the caller fails.

    count: instances, 1..:data:`MAX_INSTANCES`.  base_dir: an empty directory of the caller's:
    each instance gets ``base_dir/ardupilot_<i>``.  build: default :func:`need_ardupilot`.
    ready_timeout_s: bound on the wait for all of them, s.  home: (lat deg, lon deg, alt m
    AMSL, heading deg).  first_index: where the search for free instance numbers starts
    (default: apart for concurrent runs).  signing_keys: one MAVLink 2 signing key (32 bytes)
    per instance, loaded over its SERIAL0 (SETUP_SIGNING); None: unsigned.
    """
    if signing_keys is not None and len(signing_keys) != count:
        raise ValueError(f"signing_keys: one per instance ({count}), got {len(signing_keys)}")
    if not 1 <= count <= MAX_INSTANCES:
        raise ValueError(f"count: 1..{MAX_INSTANCES} instances, got {count}")
    build = build or need_ardupilot()
    locks: list[IO[str]] = []
    instances: list[ArduPilotInstance] = []
    start = os.getpid() % MAX_INSTANCES if first_index is None else first_index
    try:
        for k in range(MAX_INSTANCES):
            if len(locks) == count:
                break
            i = (start + k) % MAX_INSTANCES
            lock = _claim(i)
            if lock is None:
                continue
            locks.append(lock)
            workdir = base_dir / f"ardupilot_{i}"
            workdir.mkdir(parents=True)
            log_path = workdir / "console.log"
            api = API_PORT_BASE + i
            frame_path = workdir / "frame.json"
            frame_path.write_text(json.dumps(FRAME))
            extra = workdir / "fleet.parm"
            extra.write_text("".join(f"{k} {v:g}\n" for k, v in EXTRA_PARAMS.items()))
            with log_path.open("wb") as log:
                proc = subprocess.Popen(
                    [str(build.binary), "--model", f"+:{frame_path.name}", "--speedup", "1",
                     "--defaults", f"{build.defaults},{extra}", f"-I{i}", "--sysid", str(i + 1),
                     "-w",
                     "--home", ",".join(f"{x:g}" for x in home),
                     "--serial1", f"udpclient:127.0.0.1:{api}"],
                    cwd=workdir, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                )  # fmt: skip
            key = None if signing_keys is None else signing_keys[len(instances)]
            instances.append(ArduPilotInstance(i, workdir, proc, log_path, api, signing_key=key))
        if len(instances) < count:
            raise ArduPilotUnavailableError(
                f"only {len(instances)} of {count} ArduCopter instances could be given free "
                f"ports: instance i needs UDP 5501+10i and {API_PORT_BASE}+i and TCP 5760+10i and "
                f"5763+10i free, i < {MAX_INSTANCES}; another ArduPilot or test run holds them"
            )
        _wait_ready(instances, ready_timeout_s)
        yield instances
    finally:
        for inst in instances:
            stop_instance(inst)
        for lock in locks:
            lock.close()
