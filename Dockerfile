# The ragdp policy server: HTTP on 8000, gRPC on 50051, serving the shipped bundles.
#
#   docker build --target server -t ragdp-server .
#   docker run --rm -p 127.0.0.1:8000:8000 -p 127.0.0.1:50051:50051 ragdp-server
#
# Only debian:bookworm-slim is assumed (Python 3.11 from Debian). pip reaches PyPI through
# whatever proxy the build has: *.crt files in docker/ca-certificates/ are trusted first.
# torch: the CPU build, from a wheel in docker/wheels/ if there is one, else from
# TORCH_INDEX_URL (PyPI's own Linux torch is the multi-GB CUDA build).
# One stage (a multi-stage build left its 2 GB build stage behind as an untagged image after
# every build with the classic builder, which docker-compose v1 uses). What the server image
# holds: Debian's Python 3.11 (and its venv module), torch 2.13 CPU (libtorch_cpu alone is
# 0.4 GB), OpenVINO (CPU plugin, ONNX reader), ONNX Runtime and ONNX (the fast backends and their
# int8 compression), faiss, the web and gRPC stack, and the shipped bundles (models/, 64 MiB at
# most). Left out of it: torch's C++ headers, CMake files, test binaries and test suite,
# OpenVINO's GPU / NPU plugins and its TensorFlow, PaddlePaddle, PyTorch, JAX, TF Lite and GGUF
# model readers, pip, byte-code caches (the server compiles ONNX on the CPU, nothing else).
FROM debian:bookworm-slim AS server

ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV DEBIAN_FRONTEND=noninteractive PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 \
    PIP_DEFAULT_TIMEOUT=120 PIP_CERT=/etc/ssl/certs/ca-certificates.crt

# (`chmod 755 /` is belt and braces: a base image imported from a 0700 temp dir has a / that
# the non-root user cannot traverse; a plain RUN cannot always fix that, see docs/serving.md)
RUN chmod 755 / \
 && apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv libgomp1 curl \
      ca-certificates \
 && rm -rf /var/lib/apt/lists/* /usr/share/doc/* /usr/share/man/* \
 && useradd --no-create-home --uid 10001 --home-dir /app --shell /usr/sbin/nologin ragdp
# (a regular user, not --system: uid 10001 is outside the system range, which useradd warned
# about; update-ca-certificates' "rehash: warning: skipping ca-certificates.crt" is about the
# bundle file itself, harmless: its output is shown only if it fails)
COPY docker/ca-certificates/ /tmp/ca/
RUN (cp /tmp/ca/*.crt /usr/local/share/ca-certificates/ 2>/dev/null || true) \
 && (update-ca-certificates >/tmp/ca.log 2>&1 || { cat /tmp/ca.log; exit 1; }) \
 && rm -rf /tmp/ca /tmp/ca.log \
 && python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first, on its own layer: it is the big one and changes least (a local wheel in
# docker/wheels/ stays in the image's COPY layer, +0.2 GB; from TORCH_INDEX_URL nothing does)
COPY docker/wheels/ /tmp/wheels/
RUN if ls /tmp/wheels/torch-*.whl >/dev/null 2>&1; then idx=""; \
    else idx="--extra-index-url $TORCH_INDEX_URL"; fi \
 && pip install --find-links /tmp/wheels $idx "torch==2.13.0" \
 && python -W "ignore:Failed to initialize NumPy" \
      -c "import torch; assert not torch.version.cuda, 'got a CUDA build of torch'" \
 && sp=/opt/venv/lib/python3.11/site-packages/torch \
 && rm -rf $sp/include $sp/share $sp/test $sp/lib/libtorchbind_test.so \
      $sp/lib/libaoti_custom_ops.so \
 && find $sp/bin -type f ! -name torch_shm_manager -delete \
 && find /opt/venv -name __pycache__ -prune -exec rm -rf {} +

WORKDIR /app
# the dependencies before the code, so that a code change re-installs only the code
COPY pyproject.toml README.md ./
COPY docker/requirements.py docker/requirements.py
RUN pip install --find-links /tmp/wheels $(python3 docker/requirements.py serve) \
 && lib=/opt/venv/lib/python3.11/site-packages/openvino/libs \
 && rm -f $lib/libopenvino_intel_gpu_plugin.so $lib/libopenvino_intel_npu_plugin.so \
      $lib/libopenvino_tensorflow_frontend.so* $lib/libopenvino_tensorflow_lite_frontend.so* \
      $lib/libopenvino_paddle_frontend.so* $lib/libopenvino_pytorch_frontend.so* \
      $lib/libopenvino_jax_frontend.so* $lib/libopenvino_gguf_frontend.so* \
 && find /opt/venv -name __pycache__ -prune -exec rm -rf {} +
COPY ragdp/ /src/ragdp/
COPY service/ /src/service/
COPY ragdp_wire/ /src/ragdp_wire/
RUN cp pyproject.toml README.md /src/ \
 && pip install --no-deps /src \
 && python -c "import service.__main__, ragdp.runtime.ov, ragdp.runtime.ort" \
 && (pip uninstall -y pip setuptools >/dev/null 2>&1 || true) \
 && rm -rf /src /tmp/wheels docker pyproject.toml README.md \
 && find /opt/venv -name __pycache__ -prune -exec rm -rf {} +
# the shipped bundles, all served (RAGDP_BUNDLES below, as `python -m service` with no flag
# does in a checkout); the server refuses to start with a clear message if one is missing
COPY --chown=ragdp:ragdp models/ /app/models/
# the engines' exports and measured table (docker-compose keeps them on a volume); a home the
# server's user can write (ONNX Runtime keeps a telemetry device id there, OpenVINO its consent
# file: with HOME=/app, read-only to it, each warned at every start)
RUN mkdir -p /app/cache /home/ragdp && chown ragdp:ragdp /app/cache /home/ragdp
# OPENVINO_TELEMETRY_OPTOUT: OpenVINO's usage telemetry off
ENV HOME=/home/ragdp PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    RAGDP_HOST=0.0.0.0 RAGDP_HTTP_PORT=8000 RAGDP_GRPC_PORT=50051 \
    RAGDP_BUNDLES=/app/models/square_ph,/app/models/pusht RAGDP_TORCH_THREADS=1 \
    MUJOCO_GL=disable \
    RAGDP_CACHE_DIR=/app/cache OPENVINO_TELEMETRY_OPTOUT=1
USER ragdp
EXPOSE 8000 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD curl -fsS "http://127.0.0.1:${RAGDP_HTTP_PORT}/readyz" >/dev/null \
     || curl -fsSk "https://127.0.0.1:${RAGDP_HTTP_PORT}/readyz" >/dev/null || exit 1
CMD ["python", "-m", "service"]

# -- the rollout client (docker compose --profile rollout): simulators, no torch -------------
FROM debian:bookworm-slim AS client
ENV DEBIAN_FRONTEND=noninteractive PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 \
    PIP_CERT=/etc/ssl/certs/ca-certificates.crt
RUN chmod 755 / \
 && apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates libgl1 \
      libglib2.0-0 libegl1 \
 && rm -rf /var/lib/apt/lists/*
COPY docker/ca-certificates/ /tmp/ca/
RUN (cp /tmp/ca/*.crt /usr/local/share/ca-certificates/ 2>/dev/null || true) \
 && (update-ca-certificates >/tmp/ca.log 2>&1 || { cat /tmp/ca.log; exit 1; }) \
 && rm -rf /tmp/ca /tmp/ca.log \
 && python3 -m venv /opt/venv \
 && useradd --no-create-home --uid 10001 --home-dir /app --shell /usr/sbin/nologin ragdp
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 MUJOCO_GL=disable
WORKDIR /app
# robosuite without its keyboard-teleoperation dependency (pynput -> evdev: no wheel, and no
# compiler or kernel headers here): its other dependencies by name, then robosuite --no-deps
COPY pyproject.toml README.md ./
COPY docker/requirements.py docker/requirements.py
RUN pip install $(python3 docker/requirements.py client --without robosuite) \
      numba scipy Pillow termcolor opencv-python \
 && pip install --no-deps $(python3 docker/requirements.py client --only robosuite)
COPY ragdp/ ragdp/
COPY envs/ envs/
COPY client/ client/
COPY ragdp_wire/ ragdp_wire/
COPY ragdp_client/ ragdp_client/
RUN pip install --no-deps . \
 && python -c "import client.rollout, envs.tasks; envs.tasks.make_env('square_ph')"
USER ragdp
CMD ["python", "-m", "client.rollout", "--help"]
