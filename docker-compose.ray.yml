# A two-node Ray cluster serving the policy (docs/scaling.md):
#
#   export RAY_AUTH_TOKEN=$(openssl rand -hex 32)       # the cluster's shared token
#   docker compose -f docker-compose.ray.yml up -d ray-head ray-worker
#       -> python -m service.ray on the cluster: 2 replicas (each its own runtime and
#          batching); HTTP (Ray Serve's proxy) on localhost:8000, gRPC on localhost:50051
#   docker compose -f docker-compose.ray.yml --profile sweep up sweep
#       -> the demo sweep, its episodes as Ray tasks on the cluster's CPUs, against the
#          deployment; results in ./results/sweep-ray/
#
# (docker-compose v1 reads this file too.) One image for every node: docker/ray.Dockerfile.
x-node: &node
  build:
    context: .
    dockerfile: docker/ray.Dockerfile
  image: ragdp-ray:latest
  init: true                 # reaps the Ray daemons `ray start` leaves behind
  shm_size: "1gb"            # Ray's object store lives in /dev/shm
  environment: &env
    RAGDP_API_KEY: ${RAGDP_API_KEY:-}
    RAY_USAGE_STATS_ENABLED: "0"
    # Ray's token authentication: every node of the cluster needs the same token
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?export RAY_AUTH_TOKEN (e.g. openssl rand -hex 32) first}

services:
  ray-head:
    <<: *node
    # the head node (2 CPUs for Ray), then the deployment joins it and stays in the
    # foreground: `docker compose stop` removes the deployment (every held request answered)
    command: ["bash", "-c", "ray start --head --port 6379 --num-cpus 2 --include-dashboard false
              --disable-usage-stats && exec python -m service.ray --address auto --replicas 2
              --replica-cpus 1"]
    ports:
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:50051:50051"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/readyz"]
      interval: 10s
      timeout: 3s
      start_period: 180s
      retries: 3
    stop_grace_period: 60s

  ray-worker:
    <<: *node
    command: ["ray", "start", "--address", "ray-head:6379", "--num-cpus", "2", "--block",
              "--disable-usage-stats"]
    depends_on:
      - ray-head
    restart: on-failure      # until the head's GCS answers

  sweep:
    <<: *node
    profiles: ["sweep"]
    # joins the cluster as a node without CPUs (a Ray driver must run on a node), so every
    # episode runs as a task on the head's or the worker's CPUs
    command: ["bash", "-c", "ray start --address ray-head:6379 --num-cpus 0
              --disable-usage-stats && exec python -m client.sweep --task square_ph --grid demo
              --episodes 4 --num-envs 4 --horizon 100 --server http://ray-head:8000 --ray auto
              --out /app/results/sweep-ray --no-progress"]
    environment:
      <<: *env
      MUJOCO_GL: disable
    # root only so that it can write into ./results, which Docker creates root-owned on the host
    user: "0"
    volumes:
      - ./results:/app/results
    depends_on:
      ray-head:
        condition: service_healthy
