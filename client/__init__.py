"""The robot-side client: rollouts and sweeps against a ragdp server over HTTP or gRPC.
Never imports torch (tests/test_client.py::test_client_package_never_imports_torch checks)."""
