"""RAGDP's knowledge base (see store.py); `python -m ragdp.kb` rebuilds a bundle's."""

from .store import FLAT, FORMAT, KnowledgeBase, Retrieval, embed_windows, sha256_file

__all__ = ["FLAT", "FORMAT", "KnowledgeBase", "Retrieval", "embed_windows", "sha256_file"]
