"""The ragdp policy server: HTTP (FastAPI on uvicorn) and gRPC (grpc.aio) in one event loop over
one inference service (docs/serving.md).

    python -m service [--bundle [NAME=]DIR ...] [--host 127.0.0.1] [--http-port 8000]
                      [--grpc-port 50051]        (python -m service -h: every flag)

Modules, from the process down to a request:

- `__main__`: the entry point; `supervisor`: the default process model, a parent that has
  imported everything, holds the HTTP socket and forks the serving process (again at once when
  it dies; RAGDP_SUPERVISE=0: one process); `server`: both transports in one event loop
  (`Server`, and `BackgroundServer` in a thread for tests and benches); `config`: the
  settings (flags over RAGDP_* variables over defaults).
- The front ends: `http` (the FastAPI app and its guard middleware: request id, keys, body
  limits and deadlines), `connections` (uvicorn's HTTP/1.1 protocol with header deadlines and
  size caps, per-client connection limits), `grpc_server` (ragdp.v1.PolicyService, health,
  reflection, the API-key interceptor), `schemas` (the HTTP bodies as pydantic models built
  from the contract), `images` (camera frames decoded and checked); `front`: what they all do
  alike, the Ray proxy too (request ids, API keys, who is asking, Retry-After, error bodies).
- `service`: what both transports call (`PolicyService`: readiness, validation, batching,
  sessions, metrics; the error boundary); `requests`: the one request-validation path (an
  `ActRequest` -> a `Job`); `batching`: the micro-batching queue and its inference threads;
  `sessions`: the warm-start sessions, per authenticated caller; `errors`: `ServiceError` and
  the contract's `Code`; `metrics`: Prometheus.
- `registry`: the loaded bundles' policies and their warm-up; `engines`: the fast network
  engines (ragdp.runtime), built at start-up or behind a fast start.
- `admin` and `kb_worker`: the knowledge-base admin call (its work in a child process).
- `ray`: the same server as a Ray Serve deployment (`python -m service.ray`; docs/scaling.md).
"""
