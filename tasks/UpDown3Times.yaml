# UpDown3Times (sim, code id mem2). Follows the reference's generic repeated pick/place
# (`kitchen2`, _label_repeated_pick_place) in examples/libero/label_dataset_libero.py.
# Code vs comments: the docstring says "2 times" and the experiment yaml 3; the code uses up to
# 4 cycles (min(len(ids))). This file runs 4 and requires 3.
# Windows are written all grabs, then all retracts, then all places.
task: UpDown3Times
description: Pick up the box and put it back down three times.
reference: losterberg3/unimem-vla-openpi examples/libero/label_dataset_libero.py kitchen2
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
      count: 4
      expect: 3
      steps:
        grab:
          frame: "closes[k]"
        place:
          frame: "opens[k]"
        retract:                      # lift apex strictly inside (grab_k, place_k)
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
