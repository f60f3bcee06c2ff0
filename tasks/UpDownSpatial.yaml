# UpDownSpatial (sim, code id mem4). Follows the reference labeler `kitchen4`: the repeated
# pick/place helper with one cycle (grab 0, retract 3, place 6; place = the gripper-open flip).
task: UpDownSpatial
description: Pick up the box at one of several locations and put it back at its original location.
reference: losterberg3/unimem-vla-openpi examples/libero/label_dataset_libero.py kitchen4
signals:
  grip_cmd: cmd
  dz: cmd
params:
  tb: 25
  tf: 15
  history_delay: 8
events:
  - {id: 0, name: grab, phrase: grabbed box}
  - {id: 3, name: retract, phrase: retracted}
  - {id: 6, name: place, phrase: placed box}
steps:
  closes:
    sign_flips: {signal: grip_cmd, edge: neg_to_pos}
  opens:
    sign_flips: {signal: grip_cmd, edge: pos_to_neg}
  cycles:
    repeat:
      count: 1
      steps:
        grab:
          frame: "closes[k]"
        place:
          frame: "opens[k]"
        retract:
          lift_apex: {signal: dz, from: grab + 1, to: "coalesce(place, n)"}
emit:
  - {event: grab, at: cycles.grab}
  - {event: retract, at: cycles.retract}
  - {event: place, at: cycles.place}
expected_order:                         # emit writes all grabs first; the order is per cycle
  - interleave: [{at: cycles.grab}, {at: cycles.retract}, {at: cycles.place}]
windows:
  default: {back: tb, forward: tf}
history:
  delay: history_delay
write_order: declared
missing: warn
profiles:
  after_window:
    description: show each phrase right after its window ends (the xArm and paper convention)
    history: {delay: after_window}
