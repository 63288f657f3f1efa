# Expert calibration (Sec. 3.6), trajectory-bound priors (Algorithm 1) and the energy-error
# analysis at horizons 1, 5, 15, 30 (Sec. 4.5, Fig. 4).
study: sdo-paper
kind: calibration
name: calibration
inputs: {data: data.yaml, predictor: pretrain.yaml}
calibration: {energy_clip: 3.0, horizons: [1, 5, 15, 30], bootstrap_resamples: 1000}
resources: {num_gpus: 1}
