"""Dependencies of the endpoints, as ``Annotated`` aliases.

Tests swap the service with ``app.dependency_overrides[get_service]``.
"""

from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader

from services.api.service import TwinService

API_KEY_HEADER = "X-API-Key"

api_key_header = APIKeyHeader(
    name=API_KEY_HEADER,
    auto_error=False,
    description="The configured API key (the daemon's LUBTWIN_COMMAND_KEY); mutations only.",
)


def get_service(request: Request) -> TwinService:
    """The service the app's lifespan created."""
    service: TwinService = request.app.state.service
    return service


ServiceDep = Annotated[TwinService, Depends(get_service)]
ApiKeyDep = Annotated[str | None, Security(api_key_header)]
