# Coarse-to-fine SDO reward-parameter sweep (Sec. 4.3) on the validation subset, 3 seeds a cell,
# scored by the common evaluator (beta_eval = 0); the best cell is locked before the formal study.
study: sdo-paper
kind: validation
name: validation
inputs: {data: data.yaml, calibration: calibration.yaml}
ppo: {total_timesteps: 20000000}
grid:
  beta: [0.02, 0.05, 0.1]
  lambda_ref: [1.0, 2.0]
  tau_energy: [0.5, 1.0]
  tau_distance: [0.5, 1.0]
refine: {rounds: 1, points: 3, shrink: 0.5}
seeds: [0, 1, 2]
selection: max_mean_eval_return
lock_file: locks/validation.json
resources: {num_gpus: 1, group_size: 12}
