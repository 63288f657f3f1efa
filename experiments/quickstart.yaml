# The whole SDO pipeline at toy scale, on the real DeepMimic corpus, on a laptop CPU in minutes:
# dataset -> predictor pretraining -> expert calibration (+ priors, energy-error table) ->
# a two-cell validation sweep (3 seeds) that locks the SDO values -> the ungated diagnostic
# (baseline / ungated / sdo, 2 seeds) -> a paired formal comparison (baseline vs sdo, 3 seeds).
# The full study is experiments/formal.yaml (same stages, the paper's settings).
study: quickstart
stages:
  - kind: dataset
    name: data
    data:
      roles:
        pretrain: [deepmimic/backflip, deepmimic/cartwheel, deepmimic/crawl, deepmimic/dance_a,
                   deepmimic/dance_b, deepmimic/getup_facedown, deepmimic/getup_faceup, deepmimic/jump,
                   deepmimic/kick, deepmimic/punch, deepmimic/roll, deepmimic/spin, deepmimic/spinkick,
                   "walker/*"]
        calibration: [deepmimic/walk]
        validation: [deepmimic/run]
        formal: [walk_turn]

  - kind: pretrain
    name: predictor
    inputs: {data: data}
    seed: 0
    # Table 1's architecture, shrunk: same structure, tiny widths
    model: {d_model: 32, heads: 2, enc_layers: 1, dec_layers: 1, ff_dim: 64, latent_dim: 16,
            latent_hidden: 64, refine_steps: 4, refine_blocks: 2, refine_hidden: 64, time_dim: 16,
            residual: true, heading_invariant: true,   # future as a correction, in the heading frame (issue 18)
            residual_base: linear}                     # ... to a ridge forecast of the history (sdo/model/linear.py)
    train: {batch_size: 64, learning_rate: 1.0e-3, coarse_steps: 300, refine_train_steps: 200,
            eval_every: 50, patience: 4, checkpoint_every: 50}

  - kind: calibration
    name: calibration
    inputs: {data: data, predictor: predictor}
    calibration: {bootstrap_resamples: 200}

  - kind: validation
    name: validation
    inputs: {data: data, calibration: calibration}
    # Small steps around a near-deterministic policy: at this batch (512 transitions an update) larger
    # learning rates or Table 4's action std 0.2 move the mean torque away from zero faster than they
    # teach anything, so policies fall below zero torque, and std 0.2 keeps the sampled states so far
    # from the prior's targets that the sdo bonus is ~1e-15 (reports/bench/learning_curve_cpu/)
    ppo: &ppo {total_timesteps: 4096, num_envs: 16, num_steps: 32, num_minibatches: 4,
               update_epochs: 4, hidden: [64, 64], learning_rate: 3.0e-5, action_std: 0.05,
               checkpoint_every: 2}
    env: &env {episode_steps: 200}
    eval: &eval {num_envs: 8, steps: 200}
    grid: {beta: [0.05], lambda_ref: [2.0], tau_energy: [1.0], tau_distance: [0.5, 1.0]}
    seeds: [0, 1, 2]
    lock_file: "store:locks/validation.json"   # the lock belongs to this run store
    resources: {group_size: 6}

  - kind: diagnostic
    name: diagnostic
    inputs: {data: data, calibration: calibration, lock: validation}
    ppo: *ppo
    env: *env
    eval: *eval
    conditions: [baseline, ungated, sdo]
    seeds: [0, 1]
    resources: {group_size: 6}

  - kind: formal
    name: formal
    inputs: {data: data, calibration: calibration, lock: validation}
    ppo: *ppo
    env: *env
    eval: *eval
    conditions: [baseline, sdo]
    seeds: [0, 1, 2]
    resources: {group_size: 6}
