"""The wire contract (ragdp.v1) and its generated Python code; regenerate with
`python -m ragdp_wire.generate`. Importing this package never imports torch."""
