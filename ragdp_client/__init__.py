"""The robot-side ragdp client: a served policy as a local object, over HTTP or gRPC.

    pip install './[robot]'        # numpy, httpx, grpcio, protobuf: nothing else

    from ragdp_client import RemotePolicy
    with RemotePolicy("http://127.0.0.1:8000", task="square_ph") as policy:
        actions = policy.act(observation)          # (T_o, obs_dim) -> (T_a, action_dim)

The messages are the contract's dataclasses (ragdp_wire/contract.py); errors are `RequestRejected`
(not worth retrying) and `ServerUnavailable` (transient failures outlasted the retry budget).
"""

from ragdp_wire.contract import ActRequest, ActResponse, Code, PolicyInfo

from .remote import PolicyChoiceError, RemotePolicy, select_policy
from .transport import (
    GrpcTransport,
    HttpTransport,
    RemoteError,
    RequestRejected,
    RetryPolicy,
    ServerUnavailable,
    Tls,
    Transport,
    connect,
)

__all__ = ["ActRequest", "ActResponse", "Code", "GrpcTransport", "HttpTransport",
           "PolicyChoiceError", "PolicyInfo", "RemoteError", "RemotePolicy", "RequestRejected",
           "RetryPolicy", "ServerUnavailable", "Tls", "Transport", "connect", "select_policy"]
