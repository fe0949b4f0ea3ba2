# Issue 25's frontier: success against network evaluations at 1, 2 and 4 NFE on the DDPM (VP)
# policies, against their DDPM-100 base, DDIM-10 / DDIM-16 (what LeRobot and Diffusion Policy
# users run to go faster), DPM-Solver++ and the paper's RAGDP-VP (on the DDIM-10 schedule: its
# last 1, 2 or 4 steps from the noised retrieved chunk). Start sigmas and step counts of
# ragdp-sde / ragdp-warm were chosen on development seeds 300000-300059
# (bench/grids/dev-ddpm.yaml, dev-ddpm-2nfe.yaml, docs/results.md), never on the evaluation
# seeds: the default, ragdp-warm 2 NFE from sigma 0.5 (the sigma-2 rows: the first round's
# choice, kept).
#   bash docs/sweeps/frontier-ddpm/run.sh
- {name: ddpm-100, policy: ddpm, sampler: ddpm, num_steps: 100}
- {name: ddim-16, policy: ddpm, sampler: ddim, num_steps: 16, reference: ddpm-100}
- {name: ddim-10, policy: ddpm, sampler: ddim, num_steps: 10, reference: ddpm-100}
- {name: ddpm-dpmpp-4, policy: ddpm, sampler: dpmpp, num_steps: 4, reference: ddpm-100}
- {name: ddpm-dpmpp-2, policy: ddpm, sampler: dpmpp, num_steps: 2, reference: ddpm-100}
- {name: ddpm-dpmpp-1, policy: ddpm, sampler: dpmpp, num_steps: 1, reference: ddpm-100}
- {name: vp-4, policy: ddpm, sampler: ragdp-vp, num_steps: 10, leap_ratio: 0.6, base: ddim, reference: ddpm-100}
- {name: vp-2, policy: ddpm, sampler: ragdp-vp, num_steps: 10, leap_ratio: 0.8, base: ddim, reference: ddpm-100}
- {name: vp-1, policy: ddpm, sampler: ragdp-vp, num_steps: 10, leap_ratio: 0.9, base: ddim, reference: ddpm-100}
- {name: sde-1-s0.5, policy: ddpm, sampler: ragdp-sde, num_steps: 1, start_sigma: 0.5, reference: ddpm-100}
- {name: warm-1-s0.5, policy: ddpm, sampler: ragdp-warm, num_steps: 1, start_sigma: 0.5, reference: ddpm-100}
- {name: warm-2-s0.5, policy: ddpm, sampler: ragdp-warm, num_steps: 2, start_sigma: 0.5, reference: ddpm-100}
- {name: sde-2-s0.5, policy: ddpm, sampler: ragdp-sde, num_steps: 2, start_sigma: 0.5, reference: ddpm-100}
- {name: sde-2-s2, policy: ddpm, sampler: ragdp-sde, num_steps: 2, start_sigma: 2.0, reference: ddpm-100}
- {name: warm-2-s2, policy: ddpm, sampler: ragdp-warm, num_steps: 2, start_sigma: 2.0, reference: ddpm-100}
- {name: sde-4-s2, policy: ddpm, sampler: ragdp-sde, num_steps: 4, start_sigma: 2.0, reference: ddpm-100}
- {name: warm-4-s2, policy: ddpm, sampler: ragdp-warm, num_steps: 4, start_sigma: 2.0, reference: ddpm-100}
