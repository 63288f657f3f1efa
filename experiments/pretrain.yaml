# High-level predictor pretraining (paper Sec. 3.3-3.4): Table 1 at full size, two stages
# (coarse Transformer, Eq. 7; then the 20-step refiner with the Transformer frozen, Eq. 8).
study: sdo-paper
kind: pretrain
name: predictor
inputs: {data: data.yaml}
seed: 0
# Table 1 sizes: d_model 512, 8 heads, 6/6 layers, ff 2048, latent 256, 20 refine steps; the future is
# predicted as a correction to a ridge forecast of the history, in the last frame's heading frame (issue 18:
# a prior worth following; sdo/model/linear.py)
model: {residual: true, heading_invariant: true, residual_base: linear}
train: {batch_size: 256, learning_rate: 3.0e-4, coarse_steps: 20000, refine_train_steps: 20000,
        eval_every: 500, patience: 10, checkpoint_every: 1000}
resources: {num_gpus: 1}
