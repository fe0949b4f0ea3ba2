"""One knob for the intra-op threads of everything that computes in a policy call: torch,
FAISS (OpenMP) and, through torch.get_num_threads() at build time, the ONNX Runtime and
OpenVINO backends.

FAISS's default is every core: on a shared 2-core machine its OpenMP threads then spin
against torch's and one batch-1 query over 20k keys took 16 ms instead of 0.6 ms (measured
here). torch's OpenMP setting is per thread: call this in every thread that runs a policy
(the server's inference threads do), or torch ops there run on every core (measured: an
OpenVINO-backed call took 24.6 ms in a fresh thread, 8.3 ms once the thread set 1)."""

from __future__ import annotations


def set_threads(n: int) -> None:
    import faiss
    import torch
    torch.set_num_threads(n)
    faiss.omp_set_num_threads(n)
