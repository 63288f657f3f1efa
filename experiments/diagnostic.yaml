# Ungated-prior diagnostic (Sec. 4.6, Fig. 5): baseline / ungated (c = 1, Eq. 22) / sdo (Eq. 20),
# one seed, 1M steps, on the formal reference, with the locked SDO values.
study: sdo-paper
kind: diagnostic
name: diagnostic
inputs: {data: data.yaml, calibration: calibration.yaml, lock: validation.yaml}
ppo: {total_timesteps: 1000000}
conditions: [baseline, ungated, sdo]
seeds: [0]
resources: {num_gpus: 1, group_size: 3}
