"""RAGDP: retrieval-accelerated Diffusion Policy serving."""
