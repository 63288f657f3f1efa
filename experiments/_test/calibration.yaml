study: sdo-test-multi
kind: calibration
name: calibration
inputs: {data: data.yaml, predictor: pretrain.yaml}
