# Issue 25: choosing the DDPM (VP) policies' partial-start defaults (start sigma, step count,
# solver) on development seeds 300000-300029, never on the evaluation seeds from 100000.
#   python -m client.sweep --task square_ph --grid bench/grids/dev-ddpm.yaml --episodes 30 \
#       --seed 300000 --out runs/dev-ddpm/square_ph        # and --task pusht
- {name: ddpm-100, policy: ddpm, sampler: ddpm, num_steps: 100}
- {name: ddpm-sde-1-s0.5, policy: ddpm, sampler: ragdp-sde, num_steps: 1, start_sigma: 0.5, reference: ddpm-100}
- {name: ddpm-sde-1-s1, policy: ddpm, sampler: ragdp-sde, num_steps: 1, start_sigma: 1.0, reference: ddpm-100}
- {name: ddpm-warm-1-s0.5, policy: ddpm, sampler: ragdp-warm, num_steps: 1, start_sigma: 0.5, reference: ddpm-100}
- {name: ddpm-warm-1-s1, policy: ddpm, sampler: ragdp-warm, num_steps: 1, start_sigma: 1.0, reference: ddpm-100}
- {name: ddpm-sde-2-s1, policy: ddpm, sampler: ragdp-sde, num_steps: 2, start_sigma: 1.0, reference: ddpm-100}
- {name: ddpm-sde-2-s2, policy: ddpm, sampler: ragdp-sde, num_steps: 2, start_sigma: 2.0, reference: ddpm-100}
- {name: ddpm-warm-2-s1, policy: ddpm, sampler: ragdp-warm, num_steps: 2, start_sigma: 1.0, reference: ddpm-100}
- {name: ddpm-warm-2-s2, policy: ddpm, sampler: ragdp-warm, num_steps: 2, start_sigma: 2.0, reference: ddpm-100}
