"""Scripted experts that read privileged simulator state (one module per task family)."""
