study: sdo-test-multi
kind: validation
name: sweep
inputs: {data: data.yaml, calibration: calibration.yaml}
ppo: {total_timesteps: 32, num_envs: 4, num_steps: 2, num_minibatches: 2, checkpoint_every: 2}
grid: {beta: [0.0, 0.1], lambda_ref: [2.0], tau_energy: [1.0], tau_distance: [0.5]}
seeds: [0]
resources: {group_size: 2}
lock_file: locks/sweep.json
