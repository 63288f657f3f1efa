study: sdo-test-multi
kind: pretrain
name: predictor
inputs: {data: data.yaml}
train: {coarse_steps: 3, refine_train_steps: 2, checkpoint_every: 2}
