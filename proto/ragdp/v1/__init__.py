"""Generated from policy.proto by `python -m proto.generate`; do not edit by hand."""
