"""The policy server on a Ray cluster: `python -m service.ray` (see docs/scaling.md).

- `deployment`: the Serve deployment `PolicyReplica`, one `PolicyService` (its own runtime,
  batching and metrics) per replica, behind Ray Serve's HTTP proxy with the same FastAPI app
  as `python -m service`.
- `grpc_front`: the gRPC ingress `GrpcFront`, our own grpc.aio server (the same
  `ragdp.v1.PolicyService`, health and reflection as `python -m service`) that forwards each
  request to a replica through a Serve handle.
- `proxy`: an ASGI middleware inside Serve's HTTP proxy: what the proxy answers itself (a
  replica that died mid-request, no application yet) becomes the contract's JSON errors.
- `readiness`: ready = the deployment's minimum number of replicas running, each one loaded
  and warmed up.

Nothing here is imported by `python -m service`, which needs no Ray installed.
"""

APP = "ragdp"                    # the Serve application of the policy replicas (HTTP route /)
GRPC_APP = "ragdp-grpc"          # the Serve application of the gRPC front (no HTTP route)
DEPLOYMENT = "PolicyReplica"
FRONT = "GrpcFront"
PROXY_CALLBACK = "service.ray.proxy:middlewares"
PROXY_CALLBACK_ENV = "RAY_SERVE_HTTP_PROXY_CALLBACK_IMPORT_PATH"
