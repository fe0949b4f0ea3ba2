# RAGDP-VE's leap ratio on the EDM policy (the paper's hyperparameter figure):
#   python -m client.sweep --task square_ph --grid bench/grids/leap_ratio.yaml --episodes 50 \
#       --out results/sweep/square_ph-leap-ratio
# Names match the paper grid's, so copying results/sweep/square_ph/edm-* into the output folder
# first reuses those runs (a sweep resumes configuration by configuration).
# r = 0 runs all 40 steps from the retrieved chunk + sigma_max noise; r = 0.95 runs 2.
- {name: edm-dpmpp-40, policy: edm, sampler: dpmpp, num_steps: 40}
- {name: edm-ragdp-ve-0.0, policy: edm, sampler: ragdp-ve, num_steps: 40, leap_ratio: 0.0, reference: edm-dpmpp-40}
- {name: edm-ragdp-ve-0.25, policy: edm, sampler: ragdp-ve, num_steps: 40, leap_ratio: 0.25, reference: edm-dpmpp-40}
- {name: edm-ragdp-ve-0.5, policy: edm, sampler: ragdp-ve, num_steps: 40, leap_ratio: 0.5, reference: edm-dpmpp-40}
- {name: edm-ragdp-ve-0.75, policy: edm, sampler: ragdp-ve, num_steps: 40, leap_ratio: 0.75, reference: edm-dpmpp-40}
- {name: edm-ragdp-ve-0.875, policy: edm, sampler: ragdp-ve, num_steps: 40, leap_ratio: 0.875, reference: edm-dpmpp-40}
- {name: edm-ragdp-ve-0.95, policy: edm, sampler: ragdp-ve, num_steps: 40, leap_ratio: 0.95, reference: edm-dpmpp-40}
