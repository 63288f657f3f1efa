# The corpus and its four data roles (paper Sec. 4.2, Table 3), on the DeepMimic clips in pybullet.
# validation: held out of pretraining AND calibration (walk, run); calibration: the walker clips
# (expert walking; calibration fixes statistics, it does not train, so it may overlap pretraining);
# formal: the composed >= 10 s walk-and-turn reference.
study: sdo-paper
kind: dataset
name: data
data:
  roles:
    pretrain: [deepmimic/backflip, deepmimic/cartwheel, deepmimic/crawl, deepmimic/dance_a,
               deepmimic/dance_b, deepmimic/getup_facedown, deepmimic/getup_faceup, deepmimic/jump,
               deepmimic/kick, deepmimic/punch, deepmimic/roll, deepmimic/spin, deepmimic/spinkick,
               "walker/*"]
    calibration: ["walker/*"]
    validation: [deepmimic/walk, deepmimic/run]
    formal: [walk_turn]
    allow_overlap: [[pretrain, calibration]]
