# The corpus and its four data roles (paper Sec. 4.2, Table 3), on the DeepMimic clips in pybullet.
# Roles separated as the paper separates them (Sec. 3.6, 4.2, Table 3; issue 18): calibration
# (deepmimic/walk) shares no clip with the five walker clips the formal walk_turn is composed from;
# validation (deepmimic/run) shares none with either; neither is pretrained on.
# formal: the composed >= 10 s walk-and-turn reference. sdo-data refuses (exit 2) a spec whose
# calibration or validation shares a clip with the formal reference's clips unless allow_overlap
# lists [calibration, formal] / [validation, formal].
#
# | role        | clips                                             | never pretrained on |
# | pretrain    | 13 DeepMimic non-locomotion clips + walker/* (5)  | -                   |
# | calibration | deepmimic/walk                                    | yes                 |
# | validation  | deepmimic/run                                     | yes                 |
# | formal      | walk_turn (composed from the 5 walker clips)      | sources pretrained  |
study: sdo-paper
kind: dataset
name: data
data:
  roles:
    pretrain: [deepmimic/backflip, deepmimic/cartwheel, deepmimic/crawl, deepmimic/dance_a,
               deepmimic/dance_b, deepmimic/getup_facedown, deepmimic/getup_faceup, deepmimic/jump,
               deepmimic/kick, deepmimic/punch, deepmimic/roll, deepmimic/spin, deepmimic/spinkick,
               "walker/*"]
    calibration: [deepmimic/walk]
    validation: [deepmimic/run]
    formal: [walk_turn]
