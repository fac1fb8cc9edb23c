"""Fixtures for the mission server's tests: settings on a temp dir, a hand-moved clock, a client."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.settings import Settings
from tests.service.api.api_helpers import TOKEN, Clock, small_scenario


@pytest.fixture
def scenario() -> dict[str, Any]:
    return small_scenario()


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def make_client(tmp_path: Path, clock: Clock) -> Iterator[Callable[..., TestClient]]:
    """make_client(publisher=None, **settings) -> a started TestClient on a fresh data dir."""
    clients: list[TestClient] = []

    def make(publisher: Any = None, **overrides: Any) -> TestClient:
        fields: dict[str, Any] = {"data_dir": tmp_path / "data", "token": TOKEN} | overrides
        app = create_app(Settings(**fields), publisher=publisher, clock=clock)
        client = TestClient(app, raise_server_exceptions=True)
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture
def client(make_client: Callable[..., TestClient]) -> TestClient:
    return make_client()
