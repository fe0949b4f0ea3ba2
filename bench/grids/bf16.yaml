# OpenVINO in bfloat16 (RAGDP_PRECISION=bf16): its effect on success, against the f32 frontier
# rows (docs/sweeps/<task>-frontier) on the same seeds. Served by a server started with
#   RAGDP_BACKEND=openvino RAGDP_PRECISION=bf16 python -m service --bundle models/square_ph \
#       --bundle models/pusht --http-port 18410 --grpc-port 18461
#   python -m client.sweep --task square_ph --grid bench/grids/bf16.yaml --episodes 50 \
#       --num-envs 2 --server http://127.0.0.1:18410 --out docs/sweeps/square_ph-bf16
- {name: edm-dpmpp-40, policy: edm, sampler: dpmpp, num_steps: 40}
- {name: warm-2-s2, policy: edm, sampler: ragdp-warm, num_steps: 2, start_sigma: 2.0, reference: edm-dpmpp-40}
- {name: warm-1-s0.5, policy: edm, sampler: ragdp-warm, num_steps: 1, start_sigma: 0.5, reference: edm-dpmpp-40}
- {name: sde-1-s0.5, policy: edm, sampler: ragdp-sde, num_steps: 1, start_sigma: 0.5, reference: edm-dpmpp-40}
