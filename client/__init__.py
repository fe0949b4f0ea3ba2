"""The robot-side client: rollouts and sweeps against a ragdp server over HTTP or gRPC.
Never imports torch (tests/test_client_no_torch.py checks)."""
