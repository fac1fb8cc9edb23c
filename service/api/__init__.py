"""The mission server's HTTP API (FastAPI): :func:`create_app` builds it from :class:`Settings`."""

from service.api.app import create_app

__all__ = ["create_app"]
