# TableClean (xArm, code id mem9). Follows the reference labeler `xarm9` in
# unimem-vla-openpi examples/xarm/label_dataset_xarm.py (CLI defaults).
task: TableClean
description: Grab the bottle, grab the sponge, wipe the table, place the sponge.
reference: losterberg3/unimem-vla-openpi examples/xarm/label_dataset_xarm.py xarm9
signals:
  grip: gripper
  z: mm
params:
  tb: 1
  tf: 50
  history_delay: 51
  close_threshold: 0.25
events:
  - {id: 0, name: grab_bottle, phrase: grabbed bottle}
  - {id: 1, name: grab_sponge, phrase: grabbed sponge}
  - {id: 2, name: wipe, phrase: wiped table}
  - {id: 3, name: place, phrase: placed sponge}
steps:
  closes:
    threshold_crossings: {signal: grip, threshold: close_threshold, edge: close}
  opens:
    threshold_crossings: {signal: grip, threshold: close_threshold, edge: open}
  grab_bottle:
    plateau: {signal: grip, from: "closes[0]", length: 60, tol: 0.01}
  grab_sponge:
    plateau: {signal: grip, from: "closes[1]", length: 60, tol: 0.01}
  wipe:                              # global minimum z after the sponge is grabbed
    argmin: {signal: z, from: grab_sponge}
  place:
    first_of: {list: opens, from: wipe + 1}
emit:
  - {event: grab_bottle, at: grab_bottle}
  - {event: grab_sponge, at: grab_sponge}
  - {event: wipe, at: wipe}
  - {event: place, at: place}
windows:
  default: {back: tb, forward: tf}
history:
  delay: history_delay
write_order: declared
missing: warn
profiles:
  paper:
    description: the paper appendix prompt's window (5 before, 20 after), phrase right after it
    windows:
      default: {back: 5, forward: 20}
    history: {delay: 21}
