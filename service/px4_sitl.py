"""PX4 SITL: find the real PX4 flight stack, start N instances, stop them (tests and
``fleet demo --px4`` share this; ``tests/px4.py`` adds the tests' skip-or-fail rule).

The binary is the setting ``FLEET_PX4_SITL`` (an environment variable: the path of PX4's
``px4`` executable built for SITL with the SIH simulator), by default
``../shared/px4-sitl/bin/px4`` relative to the repository root where that exists; PX4's ROMFS
(``etc/``, start-up scripts and airframes) is the directory beside its ``bin/``.  Where there is
no binary, :func:`find_px4` says why (``tests/px4.py``'s ``require_px4`` skips a test with that
reason, or fails it under ``FLEET_REQUIRE_PX4=1``; ``fleet demo --px4`` exits with it).

Each instance ``i`` runs in its own working directory (PX4 writes its parameters, logs and
dataman there) with the environment PX4's SIH quadrotor needs (``PX4_SYS_AUTOSTART=10040``,
``PX4_SIMULATOR=sihsim``, ``PX4_SIM_MODEL=sihsim_quadx``, ``HEADLESS=1``), started as
``px4 -i <i> -d <etc>``, i in 0..9.  PX4's ports are fixed by its instance number: it listens on
UDP 14580 + i (offboard/API link) and 18570 + i (ground station), 14280 + i, 13030 + i and
19450 + i (other links), and sends to 127.0.0.1:14540 + i, where a client listens
(``udpin:127.0.0.1:<14540 + i>``); its MAVLink system id is i + 1.  :func:`start_px4` picks
instance numbers no other test run holds: a lock file per instance in the temporary directory
(``continuum-fleet-px4-<i>.lock``, an advisory ``flock`` held while the instance runs) and every
one of those ports free at the moment of the pick; a port taken by something else makes it try
the next number, and it fails naming the ports when none is free.

PX4's commands (``px4-param``, ``px4-commander``, ...) are symbolic links to ``px4`` whose name
tells it what to run; a copy of the build may hold them as plain files, so each run makes its
own ``bin/`` of links in its temporary directory and starts PX4 through it.

An instance is ready when its log says ``Ready for takeoff!`` (after about 3 to 10 s; arming is
still refused as TEMPORARILY_REJECTED until EKF2 and the health checks settle, 5 to 10 s after
start).  :func:`start_px4` waits for that (bounded, :data:`READY_TIMEOUT_S`) and, whatever
happens, stops every instance it started by its own process id: SIGTERM, then SIGKILL after
:data:`STOP_TIMEOUT_S`.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, ClassVar

from service.errors import FleetError, Reason
from service.sitl_processes import claim_instance, stop_process

ROOT = Path(__file__).resolve().parents[1]
"""The repository's root."""

ENV_BINARY = "FLEET_PX4_SITL"
"""The setting naming PX4's SITL executable."""

ENV_REQUIRE = "FLEET_REQUIRE_PX4"
"""The setting that turns a missing PX4 from a skip into a failure (``1``)."""

DEFAULT_BINARY = ROOT.parent / "shared" / "px4-sitl" / "bin" / "px4"
"""Where the binary is looked for without the setting: ``../shared/px4-sitl/bin/px4``."""

ENVIRONMENT = {
    "PX4_SYS_AUTOSTART": "10040",
    "PX4_SIMULATOR": "sihsim",
    "PX4_SIM_MODEL": "sihsim_quadx",
    "HEADLESS": "1",
}
"""PX4's environment for the SIH quadrotor (airframe 10040_sihsim_quadx, about 1 kg)."""

READY_MARK = "Ready for takeoff!"
"""The log line of an instance that is up (commander, health checks started)."""

READY_TIMEOUT_S = 45.0
"""Longest wait for an instance to become ready, s."""

STOP_TIMEOUT_S = 5.0
"""Longest wait after SIGTERM before SIGKILL, s."""

MAX_INSTANCES = 10
"""Instance numbers 0..9: PX4's start-up script (etc/init.d-posix/px4-rc.mavlink) sends the
offboard link of every instance above 9 to the same port, 14549."""

API_PORT_BASE = 14540
"""PX4 instance i sends its offboard/API link to 127.0.0.1:API_PORT_BASE + i."""

PX4_PORT_BASES = (14580, 18570, 14280, 13030, 19450)
"""UDP ports PX4 instance i binds, each base + i."""


@dataclass(frozen=True)
class Px4Build:
    """Where PX4's SITL build is."""

    binary: Path
    """The ``px4`` executable."""
    etc: Path
    """Its ROMFS directory (``etc/`` beside ``bin/``)."""


def find_px4() -> tuple[Px4Build | None, str]:
    """(the build, "") when PX4 SITL is here, else (None, why not)."""
    setting = os.environ.get(ENV_BINARY, "").strip()
    binary = Path(setting) if setting else DEFAULT_BINARY
    where = f"{ENV_BINARY}={setting}" if setting else f"the default {binary}"
    if not binary.is_file():
        return None, (
            f"no PX4 SITL binary at {where}; build it (see README.md, 'PX4 SITL') and set "
            f"{ENV_BINARY} to its bin/px4"
        )
    if not os.access(binary, os.X_OK):
        return None, f"PX4 SITL binary {binary} ({where}) is not executable"
    etc = binary.resolve().parent.parent / "etc"
    if not (etc / "init.d-posix" / "rcS").is_file():
        return None, f"PX4 SITL binary {binary} has no ROMFS at {etc} (etc/init.d-posix/rcS)"
    return Px4Build(binary.resolve(), etc), ""


class Px4UnavailableError(FleetError, RuntimeError):
    """PX4 SITL is not installed here, or its instances could not be started."""


def need_px4() -> Px4Build:
    """The build, or :class:`Px4UnavailableError` saying why there is none."""
    build, why = find_px4()
    if build is None:
        raise Px4UnavailableError(Reason(ENV_BINARY, why, "see README.md, 'PX4 SITL'"))
    return build


@dataclass
class Px4Instance:
    """One running PX4 SITL instance."""

    index: int
    """PX4's instance number i."""
    workdir: Path
    """Its working directory."""
    process: subprocess.Popen[bytes]
    """Its process."""
    log_path: Path
    """Its console output (stdout and stderr)."""
    bin_dir: Path | None = None
    """The directory of ``px4`` and its command links this run started it through."""
    ready_at_s: float | None = None
    """When its log first said it was ready, s (``time.monotonic``), None before."""
    autopilot: ClassVar[str] = "px4"
    """Its ``fleet bridge --autopilot`` dialect."""
    profile: ClassVar[str] = "px4_sih_quadx"
    """The vehicle profile of its airframe (firmware_sim/vehicle_profiles)."""
    armable_after_s: ClassVar[float] = 12.0
    """PX4 SITL answers arming TEMPORARILY_REJECTED until EKF2 and its health checks settle, 5
    to 10 s after it is ready ('Ready for takeoff!'): armable this long after, s."""

    @property
    def signing_key(self) -> bytes | None:
        """Its MAVLink 2 signing key: None (this PX4 build has no message signing:
        docs/mavlink.md, "Loading the key into a real autopilot")."""
        return None

    def armable_in_s(self) -> float:
        """How long until it can be armed, s (0: now)."""
        return max(0.0, self.armable_after_s - self.ready_for_s())

    def ready_for_s(self) -> float:
        """How long it has been ready, s (0 before)."""
        return 0.0 if self.ready_at_s is None else time.monotonic() - self.ready_at_s

    @property
    def system_id(self) -> int:
        """Its MAVLink system id, i + 1."""
        return self.index + 1

    @property
    def api_port(self) -> int:
        """The UDP port it sends its offboard/API link to, 14540 + i."""
        return API_PORT_BASE + self.index

    @property
    def url(self) -> str:
        """The pymavlink URL a client listens on for it."""
        return f"udpin:127.0.0.1:{self.api_port}"

    def log_text(self) -> str:
        """Its console output so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def param(self, name: str, timeout_s: float = 10.0) -> float | None:
        """A parameter's value as this running instance reports it (``px4-param --instance i
        show NAME``), None when it has no such parameter.  timeout_s: bound on the command, s."""
        if self.bin_dir is None:
            raise Px4UnavailableError("param: this instance was not started by start_px4")
        out = subprocess.run(
            [str(self.bin_dir / "px4-param"), "--instance", str(self.index), "show", name],
            cwd=self.workdir,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        ).stdout
        for line in out.splitlines():
            # "x   SIH_T_MAX [123,456] : 5.0000"
            head, sep, value = line.rpartition(":")
            if sep and name in head.split():
                try:
                    return float(value.strip())
                except ValueError:
                    return None
        return None

    def ready(self) -> bool:
        """Whether its log says it is ready for take-off."""
        return READY_MARK in self.log_text()


def instance_ports(i: int) -> list[int]:
    """Every UDP port instance i binds, and the one its client binds, sorted."""
    return sorted([API_PORT_BASE + i, *(b + i for b in PX4_PORT_BASES)])


def _claim(i: int) -> IO[str] | None:
    """The instance's lock (held open) when no other run holds it and its ports are free."""
    return claim_instance("px4", i, instance_ports(i))


def _command_links(build: Px4Build, bin_dir: Path) -> Path:
    """A bin directory of ``px4`` and its command links (px4-param, ...); returns its px4."""
    bin_dir.mkdir(parents=True, exist_ok=True)
    px4 = bin_dir / "px4"
    px4.symlink_to(build.binary)
    for entry in build.binary.parent.iterdir():
        name = entry.name
        if name.startswith("px4-") and not name.endswith(".sh"):
            (bin_dir / name).symlink_to("px4")
    alias = build.binary.parent / "px4-alias.sh"
    if alias.is_file():
        (bin_dir / alias.name).write_bytes(alias.read_bytes())
    return px4


def stop_instance(inst: Px4Instance, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
    """Stop one instance by its own process id: SIGTERM, then SIGKILL after timeout_s (s).

    Returns its exit status (None when it could not be reaped).
    """
    return stop_process(inst.process, timeout_s)


@contextlib.contextmanager
def start_px4(
    count: int,
    base_dir: Path,
    *,
    build: Px4Build | None = None,
    ready_timeout_s: float = READY_TIMEOUT_S,
) -> Iterator[list[Px4Instance]]:
    """Start count PX4 SITL instances under base_dir, wait until each is ready, yield them.

    count: instances, 1..:data:`MAX_INSTANCES`.  base_dir: an empty directory of the test's
    (``tmp_path``): each instance gets ``base_dir/px4_<i>``, and the command links
    ``base_dir/bin``.  build: the build (default :func:`need_px4`).
    ready_timeout_s: bound on the wait for all of them, s.
    Every instance started is stopped on exit, also when starting or the test fails.
    """
    if not 1 <= count <= MAX_INSTANCES:
        raise ValueError(f"count: 1..{MAX_INSTANCES} instances, got {count}")
    build = build or need_px4()
    px4 = _command_links(build, base_dir / "bin")
    locks: list[IO[str]] = []
    instances: list[Px4Instance] = []
    env = {**os.environ, **ENVIRONMENT}
    try:
        start = os.getpid() % MAX_INSTANCES  # concurrent runs start their search apart
        for k in range(MAX_INSTANCES):
            if len(locks) == count:
                break
            i = (start + k) % MAX_INSTANCES
            lock = _claim(i)
            if lock is None:
                continue
            locks.append(lock)
            workdir = base_dir / f"px4_{i}"
            workdir.mkdir()
            log_path = workdir / "console.log"
            with log_path.open("wb") as log:
                proc = subprocess.Popen(
                    [str(px4), "-i", str(i), "-d", str(build.etc)],
                    cwd=workdir,
                    env=env,
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            instances.append(Px4Instance(i, workdir, proc, log_path, px4.parent))
        if len(instances) < count:
            raise Px4UnavailableError(
                f"only {len(instances)} of {count} PX4 instances could be given free ports: "
                f"instance i needs UDP {API_PORT_BASE}+i and "
                f"{', '.join(f'{b}+i' for b in PX4_PORT_BASES)} free, i < {MAX_INSTANCES} (PX4 "
                "sends every instance above 9 to 14549); "
                "another PX4 or test run holds them"
            )
        deadline = time.monotonic() + ready_timeout_s
        pending = list(instances)
        while pending and time.monotonic() < deadline:
            for inst in list(pending):
                if inst.process.poll() is not None:
                    raise Px4UnavailableError(
                        f"PX4 instance {inst.index} exited with status "
                        f"{inst.process.returncode} before it was ready; its log ends:\n"
                        f"{inst.log_text()[-3000:]}"
                    )
                if inst.ready():
                    inst.ready_at_s = time.monotonic()
                    pending.remove(inst)
            time.sleep(0.1)
        if pending:
            raise Px4UnavailableError(
                f"PX4 instances {[p.index for p in pending]} not ready ('{READY_MARK}') within "
                f"{ready_timeout_s} s; the first's log ends:\n{pending[0].log_text()[-3000:]}"
            )
        yield instances
    finally:
        for inst in instances:
            stop_instance(inst)
        for lock in locks:
            lock.close()
