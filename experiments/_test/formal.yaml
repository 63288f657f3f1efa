# Test-only: pulls in validation.yaml -> calibration.yaml -> pretrain.yaml -> data.yaml.
study: sdo-test-multi
kind: formal
name: formal
inputs: {data: data.yaml, calibration: calibration.yaml, lock: validation.yaml}
ppo: {total_timesteps: 32, num_envs: 4, num_steps: 2, num_minibatches: 2, checkpoint_every: 2}
seeds: [0, 1]
resources: {group_size: 2}
