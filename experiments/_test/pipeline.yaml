# Test-only: the whole pipeline at toy scale in one file (driven by tests/_orchestrate_stages.py).
study: sdo-test
stages:
  - kind: dataset
    name: data
    data:
      roles: {pretrain: ["walker/*"], calibration: ["deepmimic/walk"], validation: ["deepmimic/run"]}
  - kind: pretrain
    name: predictor
    inputs: {data: data}
    model: {d_model: 16, heads: 2, enc_layers: 1, dec_layers: 1, ff_dim: 32, latent_dim: 8}
    train: {coarse_steps: 6, refine_train_steps: 4, checkpoint_every: 2}
    seed: 0
  - kind: calibration
    name: calibration
    inputs: {data: data, predictor: predictor}
  - kind: validation
    name: sweep
    inputs: {data: data, calibration: calibration}
    ppo: &ppo {total_timesteps: 64, num_envs: 4, num_steps: 2, num_minibatches: 2, checkpoint_every: 3}
    grid: {beta: [0.0, 0.1], lambda_ref: [2.0], tau_energy: [1.0], tau_distance: [0.5]}
    refine: {rounds: 1, points: 3, shrink: 0.5}
    seeds: [0, 1]
    resources: {group_size: 4}
    lock_file: locks/sweep.json
  - kind: diagnostic
    name: diagnostic
    inputs: {data: data, calibration: calibration, lock: sweep}
    ppo: *ppo
    seeds: [0]
    resources: {group_size: 3}
  - kind: formal
    name: formal
    inputs: {data: data, calibration: calibration, lock: sweep}
    ppo: *ppo
    seeds: [0, 1]
    resources: {group_size: 2}
