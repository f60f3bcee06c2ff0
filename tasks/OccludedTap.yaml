# OccludedTap (sim, code id mem3). Follows the reference labeler `kitchen3` in
# examples/libero/label_dataset_libero.py: 0 -> 1|2 -> 3 -> 4|5.
# The reference takes the sides per run (--drop-side / --tap-side) because its datasets were
# recorded one side per run. Here the side of each drop and tap is read from the eef's y at that
# frame (left = +y, the robot's left), so datasets with both sides label per episode. To force
# one side for a whole run, as the reference does:
#   unimem label --task OccludedTap --set left_min_y=-1e9     # every drop/tap is "left"
#   unimem label --task OccludedTap --set left_min_y=1e9      # every drop/tap is "right"
task: OccludedTap
description: Pick the box, place it in a bin, retract so the bins are hidden, tap the bin that holds the box.
reference: losterberg3/unimem-vla-openpi examples/libero/label_dataset_libero.py kitchen3
signals:
  grip_cmd: cmd
  x: any
  y: any
params:
  tb: 25
  tf: 15
  history_delay: 8
  left_min_y: 0                         # y (signal units) above which a drop/tap is on the left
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
    frame: "closes[0]"
  drop:
    first_of: {list: opens, from: grab + 1}
  retract:                              # the most -x point after the drop
    argmin: {signal: x, from: drop + 1}
  tap:                                  # fixed at 20 frames before the end, not detected
    frame: max(n - tap_from_end, 0)
emit:                                   # the side is the eef's y at the trigger frame
  - {event: grab, at: grab}
  - {event: drop_left, at: drop, when: [{signal: y, gt: left_min_y}], optional: true}
  - {event: drop_right, at: drop, when: [{signal: y, le: left_min_y}], optional: true}
  - {event: retract, at: retract}
  - {event: tap_left, at: tap, when: [{signal: y, gt: left_min_y}], optional: true}
  - {event: tap_right, at: tap, when: [{signal: y, le: left_min_y}], optional: true}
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
    history: {delay: after_window}
