# Issue 18 on this CPU: is "stage 1 keeps its starting point" an artefact of evaluating every 100 steps
# at learning rate 1e-3? The 0.07M ridge-base predictor of prior_cpu.yaml (predictor_xs_linear) trained
# at learning rates 1e-4 and 3e-5 (the latter with weight decay 0.3), held-out error evaluated every
# 10 steps, each with its calibration stage.
#   sdo-run experiments/prior_lr_cpu.yaml --executor inprocess --store /tmp/prior_lr/runs --no-mlflow --no-report
#   python scripts/collect_prior.py --store /tmp/prior_lr/runs --out reports/energy/cpu_lr
study: sdo-prior-lr-cpu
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
    name: predictor_lr1e4
    inputs: {data: data}
    seed: 0
    model: &xs {d_model: 32, heads: 2, enc_layers: 1, dec_layers: 1, ff_dim: 64, latent_dim: 16,
                latent_hidden: 64, refine_steps: 4, refine_blocks: 2, refine_hidden: 64, time_dim: 16,
                residual: true, heading_invariant: true, residual_base: linear}
    train: {batch_size: 64, learning_rate: 1.0e-4, weight_decay: 1.0e-2, coarse_steps: 1500,
            refine_train_steps: 300, eval_every: 10, patience: 20, checkpoint_every: 500,
            refine_learning_rate: 1.0e-4}

  - kind: pretrain
    name: predictor_lr3e5_wd
    inputs: {data: data}
    seed: 0
    model: *xs
    train: {batch_size: 64, learning_rate: 3.0e-5, weight_decay: 0.3, coarse_steps: 1500,
            refine_train_steps: 300, eval_every: 10, patience: 20, checkpoint_every: 500,
            refine_learning_rate: 1.0e-4}

  - kind: calibration
    name: calibration_lr1e4
    inputs: {data: data, predictor: predictor_lr1e4}
    calibration: &cal {bootstrap_resamples: 500}

  - kind: calibration
    name: calibration_lr3e5_wd
    inputs: {data: data, predictor: predictor_lr3e5_wd}
    calibration: *cal
