"""The API's one error hierarchy: a root error carrying message, status and fields.

Every error response has the body ``schemas.api.ErrorBody``; ``services.api.app`` maps these
errors (and FastAPI's validation errors and Starlette's HTTP errors) to it in one place.
"""

from schemas.api import ErrorBody, ErrorDetail, FieldError


class ApiError(Exception):
    """Root of the API's errors, carrying HTTP status, code and message.

    The message says what was wrong and what was expected; ``fields`` name the invalid parts
    of the request.
    """

    status = 500
    code = "internal_error"

    def __init__(
        self,
        message: str,
        *,
        fields: list[FieldError] | None = None,
        headers: dict[str, str] | None = None,
        code: str | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.fields = fields or []
        self.headers = headers or {}
        if code is not None:
            self.code = code

    def body(self) -> ErrorBody:
        """The response body."""
        return ErrorBody(
            error=ErrorDetail(
                status=self.status, code=self.code, message=self.message, fields=self.fields
            )
        )


class NotFound(ApiError):
    """An unknown line, track, lubricator or route."""

    status = 404
    code = "not_found"


class InvalidRequest(ApiError):
    """A request that is well-formed but asks for something impossible."""

    status = 422
    code = "invalid_request"

    def __init__(
        self,
        message: str,
        *,
        loc: list[str | int] | None = None,
        code: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        fields = [FieldError(loc=loc, message=message, type=code or self.code)] if loc else None
        super().__init__(message, fields=fields, headers=headers, code=code)


class PayloadTooLarge(ApiError):
    """A request body larger than the server accepts."""

    status = 413
    code = "payload_too_large"


class Unauthorized(ApiError):
    """A mutation without an API key."""

    status = 401
    code = "unauthorized"


class Forbidden(ApiError):
    """A mutation with a wrong key, or with mutations disabled."""

    status = 403
    code = "forbidden"


class Conflict(ApiError):
    """A command the twin refused (a repeated id, or it no longer fits the state)."""

    status = 409
    code = "conflict"


class TooBusy(ApiError):
    """More what-ifs running and waiting than the server takes."""

    status = 429
    code = "too_busy"


class NotReady(ApiError):
    """The twin is still warming up or loading its state, or cannot be reached."""

    status = 503
    code = "not_ready"


class Unavailable(ApiError):
    """The twin did not answer in time, or a what-if ran out of its time budget."""

    status = 503
    code = "unavailable"
