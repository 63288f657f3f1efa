study: sdo-test-multi
kind: dataset
name: data
data:
  roles: {pretrain: ["walker/*"], calibration: ["deepmimic/walk"], validation: ["deepmimic/run"]}
