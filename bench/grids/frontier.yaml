# Issue 18's frontier: success against network evaluations at 1, 2 and 4 NFE on the EDM
# policy, for the plain solver, the paper's RAGDP-VE and the new starts (ragdp-sde,
# ragdp-warm), beside the 40-step base. Start sigmas were chosen on development
# seeds 300000-300029 (docs/results.md), never on the evaluation seeds.
#   python -m client.sweep --task square_ph --grid bench/grids/frontier.yaml --episodes 50
- {name: edm-dpmpp-40, policy: edm, sampler: dpmpp, num_steps: 40}
- {name: edm-dpmpp-4, policy: edm, sampler: dpmpp, num_steps: 4, reference: edm-dpmpp-40}
- {name: edm-dpmpp-2, policy: edm, sampler: dpmpp, num_steps: 2, reference: edm-dpmpp-40}
- {name: edm-dpmpp-1, policy: edm, sampler: dpmpp, num_steps: 1, reference: edm-dpmpp-40}
- {name: edm-ragdp-ve-0.9, policy: edm, sampler: ragdp-ve, num_steps: 40, leap_ratio: 0.9, reference: edm-dpmpp-40}
- {name: edm-ragdp-ve-0.95, policy: edm, sampler: ragdp-ve, num_steps: 40, leap_ratio: 0.95, reference: edm-dpmpp-40}
- {name: edm-ragdp-ve-0.975, policy: edm, sampler: ragdp-ve, num_steps: 40, leap_ratio: 0.975, reference: edm-dpmpp-40}
- {name: sde-1-s0.5, policy: edm, sampler: ragdp-sde, num_steps: 1, start_sigma: 0.5, reference: edm-dpmpp-40}
- {name: sde-2-s2, policy: edm, sampler: ragdp-sde, num_steps: 2, start_sigma: 2.0, reference: edm-dpmpp-40}
- {name: sde-4-s2, policy: edm, sampler: ragdp-sde, num_steps: 4, start_sigma: 2.0, reference: edm-dpmpp-40}
- {name: warm-1-s0.5, policy: edm, sampler: ragdp-warm, num_steps: 1, start_sigma: 0.5, reference: edm-dpmpp-40}
- {name: warm-2-s2, policy: edm, sampler: ragdp-warm, num_steps: 2, start_sigma: 2.0, reference: edm-dpmpp-40}
- {name: warm-4-s2, policy: edm, sampler: ragdp-warm, num_steps: 4, start_sigma: 2.0, reference: edm-dpmpp-40}
# (ragdp-auto's row, auto-s0.5, was measured here and the sampler removed since: its summaries
# stay in docs/sweeps/frontier/, docs/results.md)
