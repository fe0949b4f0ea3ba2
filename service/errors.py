"""The server's error classes, each with its HTTP status and gRPC status code, so that both
transports answer the same failure the same way."""

from __future__ import annotations

import enum


class Code(enum.Enum):
    #                   HTTP   gRPC status code name
    INVALID_ARGUMENT = (422, "INVALID_ARGUMENT")   # bad observation, unknown policy/sampler, ...
    UNAVAILABLE = (503, "UNAVAILABLE")             # not ready yet, or shutting down
    RESOURCE_EXHAUSTED = (503, "RESOURCE_EXHAUSTED")  # the queue is full: retry later
    DEADLINE_EXCEEDED = (504, "DEADLINE_EXCEEDED")  # the client's deadline passed
    UNAUTHENTICATED = (401, "UNAUTHENTICATED")
    INTERNAL = (500, "INTERNAL")

    @property
    def http_status(self) -> int:
        return self.value[0]

    @property
    def grpc_name(self) -> str:
        return self.value[1]

    @property
    def label(self) -> str:
        """The `status` label in metrics."""
        return self.name.lower()


class ServiceError(Exception):
    def __init__(self, code: Code, message: str):
        super().__init__(message)
        self.code, self.message = code, message


def invalid(message: str) -> ServiceError:
    return ServiceError(Code.INVALID_ARGUMENT, message)
