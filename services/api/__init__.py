"""The REST API of the twin (FastAPI): current state and what-if dosing queries (SPEC §5).

``create_app(source)`` builds the app; a source says where the twin is: ``LocalSource`` (a
daemon in this process), ``ZenohSource`` (a daemon elsewhere, over Zenoh) or
``MemorySource`` (handlers in memory). ``ApiServer`` serves an app with uvicorn in a thread.
"""

from services.api.app import create_app
from services.api.server import ApiServer, ApiServerError, parse_http
from services.api.service import TwinService
from services.api.settings import ApiSettings
from services.api.sources.base import TwinSource
from services.api.sources.local import LocalSource
from services.api.sources.memory import MemorySource
from services.api.sources.zenoh import ZenohSource

__all__ = [
    "ApiServer",
    "ApiServerError",
    "ApiSettings",
    "LocalSource",
    "MemorySource",
    "TwinService",
    "TwinSource",
    "ZenohSource",
    "create_app",
    "parse_http",
]
