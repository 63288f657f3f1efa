# The corpus of data.yaml plus a left-right mirrored copy of every clip ("<name>_mirror"): twice the
# pretraining windows. A mirrored clip is split like its source (sdo.model.windows.clip_groups), so a
# held-out block's mirror image never trains. Calibration (walk) and validation (run) keep their mirrors; roles as in data.yaml.
study: sdo-paper
kind: dataset
name: data
data:
  mirror: true
  roles:
    pretrain: ["deepmimic/backflip*", "deepmimic/cartwheel*", "deepmimic/crawl*", "deepmimic/dance_a*",
               "deepmimic/dance_b*", "deepmimic/getup_facedown*", "deepmimic/getup_faceup*", "deepmimic/jump*",
               "deepmimic/kick*", "deepmimic/punch*", "deepmimic/roll*", "deepmimic/spin*", "deepmimic/spinkick*",
               "walker/*"]
    calibration: [deepmimic/walk, deepmimic/walk_mirror]
    validation: [deepmimic/run, deepmimic/run_mirror]
    formal: [walk_turn]
