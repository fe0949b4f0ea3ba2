"""RAGDP: retrieval-accelerated Diffusion Policy serving."""
__version__ = "0.1.0"
