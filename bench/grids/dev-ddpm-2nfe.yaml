# Issue 25, second development round (seeds 300000-300059, never the evaluation seeds): the
# 2-NFE start of the DDPM policies, where the first round (bench/grids/dev-ddpm.yaml, 30
# episodes) could not separate start sigmas 1 and 2 and tried none lower; RAGDP-VP's last two
# DDIM-10 steps (from sigma 0.34) beside them.
#   python -m client.sweep --task pusht --grid bench/grids/dev-ddpm-2nfe.yaml --episodes 60 \
#       --seed 300000 --out runs/dev-ddpm-2nfe/pusht
- {name: ddpm-100, policy: ddpm, sampler: ddpm, num_steps: 100}
- {name: ddpm-warm-2-s2, policy: ddpm, sampler: ragdp-warm, num_steps: 2, start_sigma: 2.0, reference: ddpm-100}
- {name: ddpm-sde-2-s2, policy: ddpm, sampler: ragdp-sde, num_steps: 2, start_sigma: 2.0, reference: ddpm-100}
- {name: ddpm-warm-2-s1, policy: ddpm, sampler: ragdp-warm, num_steps: 2, start_sigma: 1.0, reference: ddpm-100}
- {name: ddpm-sde-2-s1, policy: ddpm, sampler: ragdp-sde, num_steps: 2, start_sigma: 1.0, reference: ddpm-100}
- {name: ddpm-warm-2-s0.5, policy: ddpm, sampler: ragdp-warm, num_steps: 2, start_sigma: 0.5, reference: ddpm-100}
- {name: ddpm-sde-2-s0.5, policy: ddpm, sampler: ragdp-sde, num_steps: 2, start_sigma: 0.5, reference: ddpm-100}
- {name: ddpm-vp-2, policy: ddpm, sampler: ragdp-vp, num_steps: 10, leap_ratio: 0.8, base: ddim, reference: ddpm-100}
