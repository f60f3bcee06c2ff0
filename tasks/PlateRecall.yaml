# PlateRecall (sim, code id mem6). Follows the reference labeler `kitchen6`: 9 -> 10.
# The vocabulary is the reference's shared LIBERO one ("got butter", "tapped plate").
task: PlateRecall
description: Pick the box from one of four plates, place it aside, tap the plate it came from.
reference: losterberg3/unimem-vla-openpi examples/libero/label_dataset_libero.py kitchen6
signals:
  grip_cmd: cmd
  z: any
params:
  tb: 25
  tf: 15
  history_delay: 8
  tail: 30
events:
  - {id: 9, name: got_butter, phrase: got butter}
  - {id: 10, name: tap_plate, phrase: tapped plate}
steps:
  closes:
    sign_flips: {signal: grip_cmd, edge: neg_to_pos}
  got_butter:
    frame: "closes[0]"
  tap_plate:                           # lowest z over the last 30 frames
    argmin: {signal: z, from: n - tail}
emit:
  - {event: got_butter, at: got_butter}
  - {event: tap_plate, at: tap_plate}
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
