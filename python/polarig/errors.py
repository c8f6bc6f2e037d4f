"""Exceptions: every JSON-RPC error from polarigd becomes a PolarigError
carrying its code, its stable `reason` slug and the operator's sentence."""

from __future__ import annotations


class PolarigError(Exception):
    """An error answer from polarigd (or a client-side failure, code None)."""

    code: int | None = None

    def __init__(self, message: str, code: int | None = None, reason: str | None = None,
                 data: dict | None = None, method: str | None = None):
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code
        self.data = data or {}
        self.reason = reason if reason is not None else self.data.get("reason")
        self.field = self.data.get("field")
        self.device = self.data.get("device")
        self.method = method  # the method whose call failed

    def __str__(self) -> str:
        where = f"{self.method}: " if self.method else ""
        extra = ""
        if self.field:
            extra += f" (field {self.field})"
        if self.device:
            extra += f" (device {self.device})"
        tag = f" [{self.code} {self.reason}]" if self.code is not None else ""
        return f"{where}{self.message}{extra}{tag}"


class ParseError(PolarigError):
    code = -32700


class InvalidRequest(PolarigError):
    code = -32600


class MethodNotFound(PolarigError):
    code = -32601


class InvalidParams(PolarigError):
    code = -32602


class InternalError(PolarigError):
    code = -32603


class StateError(PolarigError):
    """-32001: not allowed now (busy, no_session, not_paused, timeout ...)."""
    code = -32001


class DeviceFault(PolarigError):
    code = -32002


class NotFound(PolarigError):
    code = -32003


class Locked(PolarigError):
    code = -32004


class Unauthorized(PolarigError):
    """-32005: login_required, bad_token or read_only."""
    code = -32005


class StorageError(PolarigError):
    code = -32006


class ConnectionClosed(PolarigError):
    """The connection ended; pending calls fail with this (or with the error
    the daemon sent just before closing, e.g. message_too_large)."""


class Timeout(PolarigError, TimeoutError):
    """A client-side wait passed its deadline (the daemon may still answer)."""

    def __init__(self, message: str, method: str | None = None):
        super().__init__(message, reason="timeout", method=method)


_BY_CODE = {cls.code: cls for cls in (ParseError, InvalidRequest, MethodNotFound, InvalidParams,
                                      InternalError, StateError, DeviceFault, NotFound, Locked,
                                      Unauthorized, StorageError)}


def from_response(error: dict, method: str | None = None) -> PolarigError:
    """The exception for a JSON-RPC `error` object."""
    code = error.get("code")
    data = error.get("data") if isinstance(error.get("data"), dict) else {}
    message = error.get("message") or f"error {code}"
    cls = _BY_CODE.get(code, PolarigError)
    return cls(str(message), code=code, data=data, method=method)
