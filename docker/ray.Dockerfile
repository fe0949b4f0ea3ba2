# One image for every node of a Ray cluster (docker-compose.ray.yml): the policy server
# (torch CPU, the serve and fast extras), Ray Serve (the ray extra) and the rollout client's
# simulators, in one venv: Ray runs a node's tasks and actors in its own Python, so each node
# needs everything the cluster runs (replicas, episodes) at the same versions.
#
#   docker build -f docker/ray.Dockerfile -t ragdp-ray .
#
# As the main Dockerfile: debian:bookworm-slim, certificates from docker/ca-certificates/,
# torch from a wheel in docker/wheels/ when there is one, robosuite without pynput (evdev).
FROM debian:bookworm-slim

ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV DEBIAN_FRONTEND=noninteractive PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 \
    PIP_DEFAULT_TIMEOUT=120 PIP_CERT=/etc/ssl/certs/ca-certificates.crt

RUN chmod 755 / \
 && apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates libgomp1 \
      curl libgl1 libglib2.0-0 libegl1 \
 && rm -rf /var/lib/apt/lists/*
COPY docker/ca-certificates/ /tmp/ca/
RUN (cp /tmp/ca/*.crt /usr/local/share/ca-certificates/ 2>/dev/null || true) \
 && (update-ca-certificates >/tmp/ca.log 2>&1 || { cat /tmp/ca.log; exit 1; }) \
 && rm -rf /tmp/ca /tmp/ca.log \
 && python3 -m venv /opt/venv \
 && useradd --no-create-home --uid 10001 --home-dir /app --shell /usr/sbin/nologin ragdp
ENV PATH=/opt/venv/bin:$PATH
COPY docker/wheels/ /tmp/wheels/
RUN if ls /tmp/wheels/torch-*.whl >/dev/null 2>&1; then idx=""; \
    else idx="--extra-index-url $TORCH_INDEX_URL"; fi \
 && pip install --find-links /tmp/wheels $idx "torch==2.13.0" \
 && python -W "ignore:Failed to initialize NumPy" \
      -c "import torch; assert not torch.version.cuda, 'got a CUDA build of torch'"

WORKDIR /app
COPY pyproject.toml README.md ./
COPY docker/requirements.py docker/requirements.py
RUN pip install --find-links /tmp/wheels \
      $(python3 docker/requirements.py serve fast ray client --without robosuite) \
      numba scipy Pillow termcolor opencv-python \
 && pip install --no-deps $(python3 docker/requirements.py client --only robosuite)
COPY ragdp/ ragdp/
COPY service/ service/
COPY ragdp_wire/ ragdp_wire/
COPY envs/ envs/
COPY client/ client/
COPY ragdp_client/ ragdp_client/
RUN pip install --no-deps . \
 && python -c "import service.ray.deployment, client.rollout, envs.tasks; \
envs.tasks.make_env('square_ph')"
COPY --chown=ragdp:ragdp models/ /app/models/
ENV PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 MUJOCO_GL=disable HOME=/app \
    RAGDP_HOST=0.0.0.0 RAGDP_HTTP_PORT=8000 RAGDP_GRPC_PORT=50051 \
    RAGDP_BUNDLES=/app/models/square_ph,/app/models/pusht RAGDP_TORCH_THREADS=1 \
    RAGDP_CACHE_DIR=/tmp/ragdp-cache RAY_USAGE_STATS_ENABLED=0 \
    NUMBA_CACHE_DIR=/tmp/numba-cache MPLCONFIGDIR=/tmp/matplotlib
# (numba: robosuite's jitted helpers cache next to themselves or under $HOME, neither of
# which the non-root user may write; without a cache dir every episode task fails)
USER ragdp
EXPOSE 8000 50051 6379
CMD ["python", "-m", "service.ray", "--help"]
