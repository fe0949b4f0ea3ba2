# docker compose --profile rollout build             -> both images (a plain `build` builds
#                                                        only the server's: the rollout
#                                                        client is in a profile)
# docker compose up -d                                -> the policy server (the fast runtime:
#                                                        OpenVINO / ONNX Runtime, picked per
#                                                        batch size): HTTP localhost:8000,
#                                                        gRPC 50051
# docker compose --profile rollout run --rm rollout   -> a rollout client against it, 10
#                                                        episodes into ./results; returns
# docker compose down                                 -> stops the server
# (docker-compose v1 reads this file too.)
services:
  server:
    build:
      context: .
      target: server
    image: ragdp-server:latest
    environment:
      RAGDP_HOST: 0.0.0.0
      RAGDP_BUNDLES: /app/models/square_ph,/app/models/pusht    # every shipped bundle
      RAGDP_MAX_BATCH: "16"
      RAGDP_MAX_WAIT_MS: "2"
      RAGDP_QUEUE_SIZE: "64"
      RAGDP_TORCH_THREADS: "1"
      RAGDP_API_KEY: ${RAGDP_API_KEY:-}
      # TLS on both ports (docs/serving.md#tls): put server.crt / server.key (and, for mutual
      # TLS, the robots' CA as client-ca.crt) in ./certs, uncomment its volume below and run
      #   RAGDP_TLS_CERT_FILE=/certs/server.crt RAGDP_TLS_KEY_FILE=/certs/server.key \
      #     docker compose up
      RAGDP_TLS_CERT_FILE: ${RAGDP_TLS_CERT_FILE:-}
      RAGDP_TLS_KEY_FILE: ${RAGDP_TLS_KEY_FILE:-}
      RAGDP_TLS_CLIENT_CA_FILE: ${RAGDP_TLS_CLIENT_CA_FILE:-}
    volumes:
      # the engines' exports and measured table: a new container does not measure them again
      - ragdp-cache:/app/cache
      # - ./certs:/certs:ro
    ports:
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:50051:50051"
    healthcheck:
      # plain HTTP, or HTTPS once TLS is on (the probe skips the certificate check: loopback)
      test: ["CMD-SHELL", "curl -fsS http://127.0.0.1:8000/readyz || curl -fsSk https://127.0.0.1:8000/readyz"]
      interval: 10s
      timeout: 3s
      start_period: 60s
      retries: 3
    restart: unless-stopped

  rollout:
    profiles: ["rollout"]
    build:
      context: .
      target: client
    image: ragdp-client:latest
    # the product's rollout command as written: the server's default policy and request
    # (--overwrite: each run replaces the last one's results/rollout.json, which a rollout
    # otherwise keeps once complete)
    command: ["python", "-m", "client.rollout", "--task", "square_ph", "--episodes", "10",
              "--num-envs", "2", "--out", "/app/results/rollout.json", "--no-progress",
              "--overwrite"]
    environment:
      RAGDP_SERVER: ${RAGDP_SERVER:-http://server:8000}   # https://server:8000 with TLS on,
      RAGDP_CA_FILE: ${RAGDP_CA_FILE:-}                    # and the CA that signed it
      RAGDP_API_KEY: ${RAGDP_API_KEY:-}
      MUJOCO_GL: disable
    # root only so that it can write into ./results, which Docker creates root-owned on the
    # host; the container runs the simulators and the HTTP client, nothing else
    user: "0"
    volumes:
      - ./results:/app/results
    depends_on:
      server:
        condition: service_healthy

volumes:
  ragdp-cache:
