# UpDown (sim, code id mem1). Follows the reference labeler `kitchen1` in
# unimem-vla-openpi examples/libero/label_dataset_libero.py: 0 -> 3 -> 6.
task: UpDown
description: Pick up the box and put it back down once.
reference: losterberg3/unimem-vla-openpi examples/libero/label_dataset_libero.py kitchen1
signals:
  grip_cmd: cmd
  dz: cmd
params:
  tb: 25                  # TRANSITION_BACK_STEPS
  tf: 15                  # TRANSITION_FORWARD_STEPS
  history_delay: 8        # HISTORY_DELAY_STEPS: the phrase shows inside the window
events:
  - {id: 0, name: grab, phrase: grabbed box}
  - {id: 3, name: retract, phrase: retracted}
  - {id: 6, name: place, phrase: placed box}
steps:
  closes:
    sign_flips: {signal: grip_cmd, edge: neg_to_pos}
  grab:
    frame: "closes[0]"
  retract:                              # lift apex after the grab, unbounded
    lift_apex: {signal: dz, from: grab + 1}
  place:                                # dz back at zero after the apex
    first_where: {from: retract + 1, where: [{signal: dz, abs: true, le: 0.000001}]}   # Z_ACTION_ZERO_TOLERANCE
emit:
  - {event: grab, at: grab}
  - {event: retract, at: retract}
  - {event: place, at: place}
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
