# The formal study (Sec. 4.4, 5.3; Table 4): paired seeds 0-4, baseline vs sdo, 300M steps each,
# 2048 envs x 200 steps, evaluated by the common deterministic evaluator with beta_eval = 0.
# `sdo-run experiments/formal.yaml` runs whatever upstream work is not done yet
# (data -> predictor -> calibration -> validation sweep -> lock), then these ten runs.
study: sdo-paper
kind: formal
name: formal
inputs: {data: data.yaml, calibration: calibration.yaml, lock: validation.yaml}
include: [diagnostic.yaml]   # the ungated diagnostic runs too (it does not enter these runs' identity)
ppo: {total_timesteps: 300000000}
conditions: [baseline, sdo]
seeds: [0, 1, 2, 3, 4]
resources: {num_gpus: 1, group_size: 10}
