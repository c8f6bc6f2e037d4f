"""Python client for polarigd, the light-stage control daemon (standard
library only). See docs/python.md.

    import polarig
    with polarig.connect() as rig:                      # the Unix socket
        rig.call("session.open", subject="emily")
        take = rig.capture("smile")                     # waits for the take
        print(take["status"], take["path"])
"""

from .client import (Client, QUEUE_END_REASONS, TAKE_END_EVENTS, connect, default_socket_path,
                     read_token_file)
from .errors import (ConnectionClosed, DeviceFault, InternalError, InvalidParams, InvalidRequest, Locked,
                     MethodNotFound, NotFound, ParseError, PolarigError, StateError, StorageError, Timeout,
                     Unauthorized)

__version__ = "0.1.0"

__all__ = [
    "Client", "connect", "default_socket_path", "read_token_file", "TAKE_END_EVENTS", "QUEUE_END_REASONS",
    "PolarigError", "ParseError", "InvalidRequest", "MethodNotFound", "InvalidParams", "InternalError",
    "StateError", "DeviceFault", "NotFound", "Locked", "Unauthorized", "StorageError", "ConnectionClosed",
    "Timeout",
]
