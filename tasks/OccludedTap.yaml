# OccludedTap (sim, code id mem3). Follows the reference labeler `kitchen3` in
# examples/libero/label_dataset_libero.py: 0 -> 1|2 -> 3 -> 4|5.
# The sides are per-dataset settings, as the reference's --drop-side / --tap-side:
#   unimem label --task OccludedTap --set drop_side=right --set tap_side=right
task: OccludedTap
description: Pick the box, place it in a bin, retract so the bins are hidden, tap the bin that holds the box.
reference: unimem-reference.md §1.5 kitchen3
signals:
  grip_cmd: cmd
  x: any
params:
  tb: 25
  tf: 15
  history_delay: 8
  drop_side: left
  tap_side: left
  tap_from_end: 20
events:
  - {id: 0, name: grab, phrase: grabbed box}
  - {id: 1, name: drop_left, phrase: dropped left}
  - {id: 2, name: drop_right, phrase: dropped right}
  - {id: 3, name: retract, phrase: retracted}
  - {id: 4, name: tap_left, phrase: tapped left basket}
  - {id: 5, name: tap_right, phrase: tapped right basket}
steps:
  closes:
    sign_flips: {signal: grip_cmd, edge: neg_to_pos}
  opens:
    sign_flips: {signal: grip_cmd, edge: pos_to_neg}
  grab:
    nth: {list: closes, k: 0}
  drop:
    first_after: {list: opens, after: grab}
  retract:                              # the most -x point after the drop
    argmin: {signal: x, from: drop + 1}
  tap:
    from_end: {frames: tap_from_end}
emit:
  - {event: grab, at: grab}
  - {event: "drop_{drop_side}", at: drop}
  - {event: retract, at: retract}
  - {event: "tap_{tap_side}", at: tap}
expected_order: [{at: grab}, {at: drop}, {at: retract}, {at: tap}]
windows:
  default: {back: tb, forward: tf}
  tap_left: {back: tb, forward: 0}
  tap_right: {back: tb, forward: 0}
history:
  delay: history_delay
write_order: declared
missing: warn
out_of_order: warn                      # the tap is fixed at n-20, not detected: a late retract only warns
profiles:
  after_window:
    description: show each phrase right after its window ends (the xArm and paper convention)
    history_delay: after_window
