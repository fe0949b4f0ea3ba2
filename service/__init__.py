"""The ragdp policy server: HTTP (FastAPI) and gRPC over one inference runtime.

    python -m service [--bundle [NAME=]DIR ...] [--host 127.0.0.1] [--http-port 8000]
                      [--grpc-port 50051]

Modules: config (settings from flags and RAGDP_* variables), registry (bundle loading and
warm-up), requests (the one request-validation path), runtime (the micro-batching worker),
service (validation + runtime + metrics, shared by both transports), http and grpc_server (the
transports), metrics (Prometheus), server (both transports in one event loop).
"""
