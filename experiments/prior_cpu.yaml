# Issue 18 on this CPU: predictors of three right-sized configurations (and one without the residual
# output / heading frame, for comparison) pretrained on the separated roles of data.yaml, each with its
# calibration stage (priors, prior sanity, forecast baselines, pooled and within-clip Spearman).
#   sdo-run experiments/prior_cpu.yaml --executor inprocess --store /tmp/prior18/runs --no-mlflow --no-report
#   python scripts/collect_prior.py --store /tmp/prior18/runs --out reports/energy --tag cpu
# The GPU counterpart (Table 1 at full size and the right-sized one) is experiments/gpu_prior.yaml.
study: sdo-prior-cpu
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

  - kind: pretrain
    name: predictor_xs
    inputs: {data: data}
    seed: 0
    model: &xs {d_model: 32, heads: 2, enc_layers: 1, dec_layers: 1, ff_dim: 64, latent_dim: 16,
                latent_hidden: 64, refine_steps: 4, refine_blocks: 2, refine_hidden: 64, time_dim: 16,
                residual: true, heading_invariant: true}
    train: &train {batch_size: 64, learning_rate: 1.0e-3, weight_decay: 1.0e-2, coarse_steps: 1500,
                   refine_train_steps: 300, eval_every: 100, patience: 6, checkpoint_every: 500,
                   refine_learning_rate: 1.0e-4}

  - kind: pretrain
    name: predictor_s
    inputs: {data: data}
    seed: 0
    model: &s {d_model: 64, heads: 4, enc_layers: 2, dec_layers: 2, ff_dim: 128, latent_dim: 32,
               latent_hidden: 128, refine_steps: 8, refine_blocks: 2, refine_hidden: 128, time_dim: 32,
               residual: true, heading_invariant: true}
    train: *train

  - kind: pretrain
    name: predictor_s_plain
    inputs: {data: data}
    seed: 0
    model: {d_model: 64, heads: 4, enc_layers: 2, dec_layers: 2, ff_dim: 128, latent_dim: 32,
            latent_hidden: 128, refine_steps: 8, refine_blocks: 2, refine_hidden: 128, time_dim: 32}
    train: *train

  # the residual heads correct the ridge forecast on the history instead of the last frame
  # (PredictorConfig.residual_base: at initialisation the predictor is the ridge forecast)
  - kind: pretrain
    name: predictor_xs_linear
    inputs: {data: data}
    seed: 0
    model: {<<: *xs, residual_base: linear}
    train: *train

  - kind: pretrain
    name: predictor_s_linear
    inputs: {data: data}
    seed: 0
    model: {<<: *s, residual_base: linear}
    train: *train

  - kind: calibration
    name: calibration_xs
    inputs: {data: data, predictor: predictor_xs}
    calibration: &cal {bootstrap_resamples: 500}

  - kind: calibration
    name: calibration_s
    inputs: {data: data, predictor: predictor_s}
    calibration: *cal

  - kind: calibration
    name: calibration_xs_linear
    inputs: {data: data, predictor: predictor_xs_linear}
    calibration: *cal

  - kind: calibration
    name: calibration_s_linear
    inputs: {data: data, predictor: predictor_s_linear}
    calibration: *cal

  - kind: calibration
    name: calibration_s_plain
    inputs: {data: data, predictor: predictor_s_plain}
    calibration: *cal
