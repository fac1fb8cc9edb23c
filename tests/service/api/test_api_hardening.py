"""The mission server under attack (issue 15, item 6): slow and idle clients, too many of them,
deep nesting, bad paths, a full disk, oversized sample requests, exposed reads, the docs UI."""

from __future__ import annotations

import contextlib
import json
import resource
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import pytest
from fastapi.testclient import TestClient

from service.api.routes import MAX_OBSTACLE_BODY_BYTES, MAX_START_BODY_BYTES
from tests.service.api.api_helpers import AUTH, small_scenario, submit
from tests.service.api.live_server import fleet_command, isolation_flags, live_server

TOKEN = "hardening-token-0123456789"
AUTH_LINE = f"Authorization: Bearer {TOKEN}\r\n"
READ_LIMIT_S = 20.0
"""Longest wait for the server to answer or close one socket, s (its limits are ~1 s)."""

LOW_LIMITS = (
    "--token", TOKEN,
    "--header-timeout-s", "1",
    "--body-timeout-s", "1",
    "--keep-alive-timeout-s", "1",
    "--max-connections", "8",
)  # fmt: skip


def _address(url: str) -> tuple[str, int]:
    u = urlparse(url)
    assert u.hostname is not None and u.port is not None
    return u.hostname, u.port


def _read_until_closed(sock: socket.socket) -> bytes:
    """Everything the server sends until it closes the socket (bounded by READ_LIMIT_S and by
    1,000 reads); raises TimeoutError if it keeps the socket open."""
    sock.settimeout(READ_LIMIT_S)
    data = b""
    for _ in range(1000):
        chunk = sock.recv(65536)
        if not chunk:
            return data
        data += chunk
    raise AssertionError(f"the server sent more than expected: {data[:200]!r}")


def _status(response: bytes) -> int:
    return int(response.split(b" ", 2)[1])


def _body(response: bytes) -> dict:
    return json.loads(response.partition(b"\r\n\r\n")[2])


@contextlib.contextmanager
def _sockets(url: str, n: int) -> Iterator[list[socket.socket]]:
    socks = []
    try:
        for _ in range(n):
            socks.append(socket.create_connection(_address(url), timeout=READ_LIMIT_S))
        yield socks
    finally:
        for s in socks:
            s.close()


@pytest.mark.slow
def test_idle_connections_are_timed_out_and_capped(tmp_path: Path) -> None:
    """12 connections that send nothing against a cap of 8: each one beyond the cap closes the
    oldest idle one (503), so the first 4 are closed at once; the last 8 are answered 408 and
    closed by the header deadline; then the server answers as before.  Before the fix every
    socket stayed open for ever."""
    with live_server(tmp_path / "data", *LOW_LIMITS) as srv, _sockets(srv.url, 12) as socks:
        answers = [_read_until_closed(s) for s in socks]
        assert [_status(a) for a in answers] == [503] * 4 + [408] * 8, answers
        for a in answers:
            body = _body(a)
            assert set(body) == {"detail", "reasons"}
            assert b"connection: close" in a.lower()
        assert b"retry-after: 1" in next(a for a in answers if _status(a) == 503).lower()
        assert httpx.get(srv.url + "/healthz", timeout=10).status_code == 200


@pytest.mark.slow
def test_idle_connections_cannot_crowd_out_a_request(tmp_path: Path) -> None:
    """With the cap of 8 held by idle connections (a longer header deadline, so they stay), a
    client that sends its request at once is answered (200): its connection closes the oldest
    idle one (503) instead of being refused.  A connection with a request in progress is never
    closed for it."""
    limits = [*LOW_LIMITS, "--header-timeout-s", "30", "--body-timeout-s", "30"]
    with (
        live_server(tmp_path / "data", *limits) as srv,
        _sockets(srv.url, 7) as idle,
        _sockets(srv.url, 1) as (busy,),  # a request in progress: its body is pending
    ):
        head = "POST /missions HTTP/1.1\r\nHost: x\r\n" + AUTH_LINE
        busy.sendall((head + "Content-Length: 100\r\n\r\n{").encode())
        time.sleep(0.2)  # let the server read the headers (not asserted on)
        for _ in range(3):
            r = httpx.get(srv.url + "/healthz", timeout=10)
            assert r.status_code == 200, r.text
        # the first request took the 9th place and closed the oldest idle connection;
        # the later ones found a place free again
        assert _status(_read_until_closed(idle[0])) == 503
        for still_open in (idle[1], busy):
            still_open.settimeout(0.5)
            with pytest.raises(TimeoutError):
                still_open.recv(1)


@pytest.mark.slow
def test_headers_sent_a_byte_at_a_time_are_cut_off(tmp_path: Path) -> None:
    """A slowloris: a header byte every 0.2 s never finishes its request; the header deadline
    (1 s, from the connection's start, not its last byte) closes it with a 408."""
    with live_server(tmp_path / "data", *LOW_LIMITS) as srv, _sockets(srv.url, 1) as (sock,):
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        closed = False
        for _ in range(200):  # 40 s of trickling at most
            try:
                sock.sendall(b"X")
            except OSError:  # reset: the server closed it
                closed = True
                break
            sock.settimeout(0.2)
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            assert _status(data) == 408, data
            assert "headers" in _body(data)["detail"]
            closed = True
            break
        assert closed, "the server kept a trickling connection open"


@pytest.mark.slow
def test_a_slow_body_is_cut_off_and_holds_no_request_slot(tmp_path: Path) -> None:
    """A body that stops after 10 of its 1,000 bytes is answered 408 and closed; while it is
    pending it holds the one request slot (--max-requests 1), so another request is a JSON 503
    with Retry-After, and /healthz is still answered."""
    with (
        live_server(tmp_path / "data", *LOW_LIMITS, "--max-requests", "1") as srv,
        _sockets(srv.url, 1) as (sock,),
    ):
        head = f"POST /missions HTTP/1.1\r\nHost: x\r\n{AUTH_LINE}Content-Length: 1000\r\n\r\n"
        sock.sendall(head.encode() + b'{"name": "')
        busy = None
        for _ in range(50):  # the server has the request once it answers others 503
            busy = httpx.get(srv.url + "/missions", timeout=10)
            if busy.status_code == 503:
                break
            time.sleep(0.02)
        assert busy is not None and busy.status_code == 503, busy.text
        assert busy.headers["retry-after"] == "1"
        assert set(busy.json()) == {"detail", "reasons"}
        assert httpx.get(srv.url + "/healthz", timeout=10).status_code == 200
        answer = _read_until_closed(sock)
        assert _status(answer) == 408, answer
        assert "body" in _body(answer)["detail"]
        assert httpx.get(srv.url + "/missions", timeout=10).status_code == 200


def test_serve_refuses_more_connections_than_open_files(tmp_path: Path) -> None:
    """--max-connections above the open-files limit (ulimit -n 1024) is refused at start."""

    def low_limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 1024))

    cmd = [*fleet_command(), "serve", "--data-dir", str(tmp_path / "data"), "--port", "1"]
    cmd += [*isolation_flags(), "--max-connections", "1100"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60, preexec_fn=low_limit)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "--max-connections" in r.stderr and "ulimit -n" in r.stderr


# --- deep nesting -------------------------------------------------------------------------


def _nested(opening: bytes, n: int, prefix: bytes = b"") -> bytes:
    return prefix + opening * n


@pytest.mark.parametrize(
    "body",
    [
        _nested(b"[", 100_000),
        _nested(b'{"a":', 100_000),
        _nested(b"[", 100_000, b'{"name": "x", "agents": '),
        _nested(b"[", 1_000_000),
    ],
    ids=["brackets", "objects", "inside-a-key", "a-million"],
)
def test_deeply_nested_scenario_is_422(client: TestClient, body: bytes) -> None:
    r = client.post("/missions", content=body, headers=AUTH)
    assert r.status_code == 422, r.text
    assert r.json()["reasons"][0]["field"] == "file"
    assert "deep" in r.json()["detail"]


@pytest.mark.parametrize("route", ["start", "resume", "obstacles"])
def test_deeply_nested_small_bodies_are_422_or_413(
    client: TestClient, scenario: dict, route: str
) -> None:
    """Each body route, at its byte limit (as deep as fits) and above it: 422 or 413, JSON."""
    mid = submit(client, scenario)["id"]
    limit = MAX_OBSTACLE_BODY_BYTES if route == "obstacles" else MAX_START_BODY_BYTES
    for body in (b"[" * limit, b'{"force": ' + b"[" * (limit - 20), b"[" * 100_000):
        r = client.post(f"/missions/{mid}/{route}", content=body, headers=AUTH)
        assert r.status_code == (413 if len(body) > limit else 422), r.text
        assert set(r.json()) >= {"detail", "reasons"}


def test_recursion_anywhere_in_a_request_is_422(
    make_client: Callable[..., TestClient], tmp_path: Path
) -> None:
    """A RecursionError raised while handling a request (here: a telemetry source that recurses
    without end on subscribe) is answered 422 with the error body, not a plain-text 500."""

    class Recursing:
        def subscribe(self, mission_id: str) -> Any:
            return self.subscribe(mission_id)

    c = make_client()
    c.app.state.telemetry_source = Recursing()  # type: ignore[attr-defined]
    mid = submit(c, small_scenario())["id"]
    r = c.get(f"/missions/{mid}/live")
    assert r.status_code == 422, r.text
    assert r.json()["reasons"][0]["field"] == "body"


# --- bad paths ----------------------------------------------------------------------------

BAD_PATHS = [
    "/static/%00.js",
    "/static/a%00b/c.js",
    "/static/viewer.js%00.txt",
    "/static/" + "a" * 5000 + ".js",  # longer than a file name may be
    "/static/" + "a/" * 3000 + "x.js",  # longer than a path may be
    "/static/..%2f..%2fsettings.py",
    "/static/%2e%2e/api/app.py",
    "/static//etc/passwd",
    "/static/%ff.js",
    "/static/",
    "/missions/%00",
    "/missions/%00/plan",
    "/missions/%00/samples?dt=1",
    "/missions/%00/live",
    "/missions/" + "a" * 5000,
    "/%00",
]


@pytest.mark.parametrize("path", BAD_PATHS, ids=lambda p: p[:40])
def test_bad_paths_are_404(client: TestClient, path: str) -> None:
    r = client.get(path)
    assert r.status_code == 404, r.text
    assert set(r.json()) == {"detail", "reasons"}


def test_viewer_files_are_still_served(client: TestClient) -> None:
    for name, media in (("viewer.js", "text/javascript"), ("viewer.css", "text/css")):
        r = client.get(f"/static/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith(media)
    assert client.get("/").status_code == 200


@pytest.mark.slow
def test_nul_in_a_static_path_is_404_on_a_live_server(tmp_path: Path) -> None:
    with live_server(tmp_path / "data", "--token", TOKEN) as srv:
        for path in ("/static/%00.js", "/static/" + "b" * 5000 + ".js", "/missions/%00"):
            r = httpx.get(srv.url + path, timeout=10)
            assert r.status_code == 404, (path, r.text)
            assert set(r.json()) == {"detail", "reasons"}


# --- storage errors -----------------------------------------------------------------------


def _assert_storage_error(r: httpx.Response, status: int) -> None:
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"detail", "reasons"}
    assert body["reasons"][0]["field"] == "store"


def test_a_full_store_is_507_and_recovers(client: TestClient, scenario: dict) -> None:
    """SQLite's own SQLITE_FULL (the file capped at its current pages by ``max_page_count``):
    a submission is 507 with the error body, reads still answer, and once there is room again
    the next submission is stored."""
    submit(client, scenario)
    store = client.app.state.store  # type: ignore[attr-defined]
    (pages,) = store._conn.execute("PRAGMA page_count").fetchone()
    store._conn.execute(f"PRAGMA max_page_count = {pages}")
    r = client.post("/missions", json=small_scenario("big"), headers=AUTH)
    _assert_storage_error(r, 507)  # type: ignore[arg-type]
    assert "full" in r.json()["detail"]
    assert client.get("/missions").json()["total"] == 1
    store._conn.execute("PRAGMA max_page_count = 1073741823")
    submit(client, small_scenario("after"))
    assert client.get("/missions").json()["total"] == 2


def test_a_failing_store_is_503(client: TestClient, scenario: dict) -> None:
    """A store whose connection is gone (closed under the server): 503 with the error body and
    Retry-After, not a plain-text 500."""
    client.app.state.store._conn.close()  # type: ignore[attr-defined]
    for r in (client.get("/missions"), client.post("/missions", json=scenario, headers=AUTH)):
        _assert_storage_error(r, 503)  # type: ignore[arg-type]
        assert r.headers["retry-after"] == "5"


@contextlib.contextmanager
def _tmpfs(where: Path, size_kib: int) -> Iterator[Path]:
    """A tmpfs of size_kib KiB mounted at where (root only; skips the test otherwise)."""
    import os

    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root (id -u is not 0)")
    where.mkdir(parents=True)
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_kib}k", "tmpfs", str(where)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


def _fill(directory: Path) -> Path:
    """A file that takes every free byte of directory's file system (bounded by count)."""
    import os

    filler = directory / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        for _ in range(100_000):
            try:
                os.write(fd, b"\0" * 4096)
            except OSError:
                break
    finally:
        os.close(fd)
    return filler


@pytest.mark.slow
def test_a_full_disk_is_507_on_a_live_server(tmp_path: Path) -> None:
    """The data directory on a 2 MiB tmpfs, filled: a submission is 507 with the JSON error
    body (it was a plain-text 500), reads still answer, and after space is freed the server
    stores again without a restart."""
    with _tmpfs(tmp_path / "disk", 2048) as disk:
        data = disk / "data"
        with live_server(data, "--token", TOKEN) as srv:
            auth = {"Authorization": f"Bearer {TOKEN}"}
            first = httpx.post(srv.url + "/missions", json=small_scenario(), headers=auth)
            assert first.status_code == 201, first.text
            filler = _fill(disk)
            full = None
            for i in range(20):  # the store may have a few free pages left
                full = httpx.post(srv.url + "/missions", json=small_scenario(f"m{i}"), headers=auth)
                if full.status_code != 201:
                    break
            assert full is not None
            _assert_storage_error(full, 507)
            assert httpx.get(srv.url + "/missions").status_code == 200
            assert httpx.get(srv.url + "/healthz").status_code == 200
            filler.unlink()
            again = httpx.post(srv.url + "/missions", json=small_scenario("again"), headers=auth)
            assert again.status_code == 201, again.text


def test_an_unexpected_error_is_a_json_500(tmp_path: Path) -> None:
    """Whatever else goes wrong is still answered with the error body (a 500), never plain
    text: here a telemetry source that raises."""
    from service.api.app import create_app
    from service.settings import Settings
    from tests.service.api.api_helpers import TOKEN as UNIT_TOKEN

    class Broken:
        def subscribe(self, mission_id: str) -> Any:
            raise RuntimeError("the source broke")

    app = create_app(Settings(data_dir=tmp_path / "data", token=UNIT_TOKEN))
    with TestClient(app, raise_server_exceptions=False) as c:
        app.state.telemetry_source = Broken()
        mid = submit(c, small_scenario())["id"]
        r = c.get(f"/missions/{mid}/live")
        assert r.status_code == 500
        assert r.json() == {"detail": "internal server error (logged by the server)", "reasons": []}


# --- sample requests ----------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["npz", "json"])
def test_sample_answers_are_bounded_in_bytes(
    make_client: Callable[..., TestClient], scenario: dict, fmt: str
) -> None:
    """An answer estimated above max_sample_bytes is refused (422, before the plan is loaded)
    with the step that fits; at that step the answer is within the cap."""
    import re

    cap = 40_000
    c = make_client(max_sample_bytes=cap)
    mid = submit(c, scenario)["id"]
    r = c.get(f"/missions/{mid}/samples", params={"dt": 0.001, "format": fmt})
    assert r.status_code == 422, r.text
    reason = r.json()["reasons"][0]
    assert reason["field"] == "dt" and "max_sample_bytes" in reason["message"]
    m = re.search(r"dt >= ([0-9.e+-]+) s", reason["fix"])
    assert m is not None, reason
    dt = float(m.group(1)) * 1.0001
    ok = c.get(f"/missions/{mid}/samples", params={"dt": dt, "format": fmt})
    assert ok.status_code == 200, ok.text
    assert cap / 4 < len(ok.content) <= cap  # near the cap, never above it


def test_a_mission_too_large_to_sample_names_the_plan(
    make_client: Callable[..., TestClient], scenario: dict
) -> None:
    """When even the first and last times exceed the cap, the fix says to sample the plan."""
    c = make_client(max_sample_bytes=1024)
    mid = submit(c, scenario)["id"]
    r = c.get(f"/missions/{mid}/samples", params={"dt": 3600, "format": "npz"})
    assert r.status_code == 422
    assert "GET .../plan" in r.json()["reasons"][0]["fix"]


def test_sample_requests_at_once_are_bounded(
    make_client: Callable[..., TestClient], scenario: dict
) -> None:
    """With max_sample_requests=1 and that one slot taken, a sample request is a 503 with
    Retry-After (not queued, not computed); once it is free the request is answered."""
    c = make_client(max_sample_requests=1)
    mid = submit(c, scenario)["id"]
    slots = c.app.state.sample_slots  # type: ignore[attr-defined]
    assert slots.acquire(blocking=False)  # a sample request in progress holds it
    try:
        r = c.get(f"/missions/{mid}/samples", params={"dt": 0.5, "format": "npz"})
        assert r.status_code == 503, r.text
        assert r.headers["retry-after"] == "1"
        assert r.json()["reasons"][0]["field"] == "request"
        assert c.get(f"/missions/{mid}").status_code == 200  # other reads are not held
    finally:
        slots.release()
    assert c.get(f"/missions/{mid}/samples", params={"dt": 0.5}).status_code == 200
    r = c.get(f"/missions/{mid}/samples", params={"dt": 0.5})  # the slot was given back
    assert r.status_code == 200


# --- reads off loopback -------------------------------------------------------------------


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.20", "::"])
def test_reads_need_the_token_when_bound_beyond_loopback(
    make_client: Callable[..., TestClient], scenario: dict, host: str
) -> None:
    """Settings for a bind beyond loopback, without open_reads: a read without the token is a
    401 (it was open to anyone on the network, samples included); with the token it is
    answered; /healthz and /version stay open.  (In-process: tests bind loopback only.)"""
    c = make_client(host=host)
    mid = submit(c, scenario)["id"]
    for path in ("/missions", f"/missions/{mid}/plan", f"/missions/{mid}/samples?dt=1"):
        assert c.get(path).status_code == 401, path
        assert c.get(path, headers=AUTH).status_code == 200, path
    assert c.get("/healthz").status_code == 200
    assert c.get("/version").status_code == 200


def test_reads_stay_open_on_loopback_and_when_asked(
    make_client: Callable[..., TestClient], scenario: dict
) -> None:
    c = make_client()
    mid = submit(c, scenario)["id"]
    assert c.get(f"/missions/{mid}").status_code == 200
    data_dir = c.app.state.settings.data_dir  # type: ignore[attr-defined]
    c2 = make_client(host="0.0.0.0", open_reads=True, data_dir=data_dir)
    assert c2.get(f"/missions/{mid}").status_code == 200


# --- docs UI ------------------------------------------------------------------------------


def test_no_page_loads_anything_from_outside(client: TestClient) -> None:
    """/docs and /redoc (Swagger UI and ReDoc from a public CDN) are off: 404; the contract is
    still served at /openapi.json, and no page or file the server serves names an outside
    http(s) address to load."""
    import re

    from service.api.viewer import static_files

    for path in ("/docs", "/redoc", "/docs/oauth2-redirect"):
        assert client.get(path).status_code == 404, path
    assert client.get("/openapi.json").json()["info"]["title"]
    pages = ["/", *(f"/static/{name}" for name in static_files())]
    for path in pages:
        r = client.get(path)
        assert r.status_code == 200, path
        outside = re.findall(r"(?:src|href)\s*=\s*[\"']?(https?:)?//", r.text)
        outside += re.findall(r"(?:import|fetch)\s*\(?\s*[\"']https?://", r.text)
        assert not outside, (path, outside)
