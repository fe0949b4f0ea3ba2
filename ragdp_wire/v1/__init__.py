"""Generated from proto/ragdp/v1/policy.proto by `python -m ragdp_wire.generate`; do not
edit by hand."""
