# Issue 18 on one GPU: Table 1's predictor at full size and the right-sized one (chosen on the CPU by
# held-out error, experiments/prior_cpu.yaml -> reports/energy/cpu/right_sized.json), both with the
# residual output (a correction to a ridge forecast of the history) and the heading frame, each with its calibration stage (priors, prior sanity,
# forecast baselines, pooled and within-clip Spearman), on data.yaml's separated roles.
# Run on the GPU machine (in-process, no MLflow), then collect here:
#   sdo-run experiments/gpu_prior.yaml --executor inprocess --store /tmp/gpu18/runs --no-mlflow --no-report
#   python scripts/collect_prior.py --store /tmp/gpu18/runs --out reports/energy/gpu --dataset data/dataset.npz
study: sdo-prior-gpu
stages:
  - kind: dataset
    name: data
    data:
      from_file: data/dataset.npz
      roles:
        pretrain: [deepmimic/backflip, deepmimic/cartwheel, deepmimic/crawl, deepmimic/dance_a,
                   deepmimic/dance_b, deepmimic/getup_facedown, deepmimic/getup_faceup, deepmimic/jump,
                   deepmimic/kick, deepmimic/punch, deepmimic/roll, deepmimic/spin, deepmimic/spinkick,
                   "walker/*"]
        calibration: [deepmimic/walk]
        validation: [deepmimic/run]
        formal: [walk_turn]

  # the right-sized predictor and its calibration first: a call cut short still brings them back
  - kind: pretrain
    name: predictor_right
    inputs: {data: data}
    seed: 0
    model: {d_model: 64, heads: 4, enc_layers: 2, dec_layers: 2, ff_dim: 128, latent_dim: 32,
            latent_hidden: 128, refine_steps: 8, refine_blocks: 2, refine_hidden: 128, time_dim: 32,
            residual: true, heading_invariant: true, residual_base: linear}
    train: {batch_size: 64, learning_rate: 1.0e-3, weight_decay: 1.0e-2, coarse_steps: 6000,
            refine_train_steps: 1000, refine_learning_rate: 1.0e-4, eval_every: 100, patience: 8,
            checkpoint_every: 500}
    resources: {num_gpus: 1}

  - kind: calibration
    name: calibration_right
    inputs: {data: data, predictor: predictor_right}
    resources: {num_gpus: 1}

  - kind: pretrain
    name: predictor_table1
    inputs: {data: data}
    seed: 0
    model: {residual: true, heading_invariant: true, residual_base: linear}   # Table 1 sizes (61.6M parameters)
    train: {batch_size: 256, learning_rate: 2.0e-4, weight_decay: 1.0e-2, coarse_steps: 6000,
                   refine_train_steps: 1000, refine_learning_rate: 2.0e-5, eval_every: 100, patience: 8,
                   checkpoint_every: 500}
    resources: {num_gpus: 1}

  - kind: calibration
    name: calibration_table1
    inputs: {data: data, predictor: predictor_table1}
    resources: {num_gpus: 1}
