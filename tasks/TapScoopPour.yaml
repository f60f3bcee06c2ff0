# TapScoopPour (xArm, code id mem10). Follows the reference labeler `xarm10` in
# unimem-vla-openpi examples/xarm/label_dataset_xarm.py as run from its command line
# (main()'s defaults: --transition-back 1, --transition-forward 50).
# Code vs comments: the code's tap window is [t+5, t+31] (27 frames), not the "41 frames" its
# comment claims; the README prompt's "5 before, 20 after" and "end of the 40-frame window"
# differ from the code's per-event windows and +30 anchor. Profile `paper` gives the prompt's
# values, profile `function_defaults` the labeler function's own tb=5.
task: TapScoopPour
description: A human taps one cup; the robot grabs the spoon, scoops beans, pours them into that cup and places the spoon.
reference: losterberg3/unimem-vla-openpi examples/xarm/label_dataset_xarm.py xarm10
signals:
  human_event: flag
  grip: gripper
  z: mm
  roll: deg
  pitch: deg
  yaw: deg
params:
  tb: 1                 # --transition-back
  tf: 50                # --transition-forward
  tap_back: -5          # MEM10_TAP_BACK (--tap-back)
  tap_forward: 31       # MEM10_TAP_FORWARD (--tap-forward)
  close_threshold: 0.25 # GRIPPER_CLOSED_THRESHOLD
  scoop_anchor: 30      # MEM10_SCOOP_ANCHOR_OFFSET
events:
  - {id: 0, name: tap, phrase: human tap}
  - {id: 1, name: grab, phrase: grabbed spoon}
  - {id: 2, name: scoop, phrase: scooped beans}
  - {id: 3, name: pour, phrase: poured beans}
  - {id: 4, name: place, phrase: placed spoon}
steps:
  tap:
    flag: {signal: human_event, value: 1.0}
  closes:
    threshold_crossings: {signal: grip, threshold: close_threshold, edge: close}
  opens:
    threshold_crossings: {signal: grip, threshold: close_threshold, edge: open}
  grab_close:
    first_of: {list: closes, from: tap + 1}
  grab:
    plateau: {signal: grip, from: grab_close, length: 60, tol: 0.01}
  pitch_smooth:
    smooth: {signal: pitch, width: 5}
  dpitch:
    velocity: {signal: pitch_smooth}
  scoop_window:                     # SCOOP_DETECT_WINDOW = 40
    sliding_window:
      from: grab + 10
      to: max(grab + 11, n - 45)
      width: 40
      tests:
        - {signal: roll, stat: std, le: 5}
        - {signal: roll, stat: mean, within: [160, 200], either_sign: true}
        - {signal: yaw, stat: std, le: 5}
        - {signal: z, stat: mean, le: 255}
        - {signal: dpitch, stat: count_positive, ge: 24}   # 60 % of 40
  scoop:
    frame: min(scoop_window + scoop_anchor, n - 1)
  pour:
    argmin: {signal: roll, from: scoop + 150, to: "min(scoop + 450, n)"}
  place:                            # after the scoop, or after the grab when no scoop was found
    first_of: {list: opens, from: "coalesce(scoop, grab) + 1"}
emit:
  - {event: tap, at: tap}
  - {event: grab, at: grab}
  - {event: scoop, at: scoop}
  - {event: pour, at: pour}
  - {event: place, at: place}
windows:
  tap: {back: tap_back, forward: tap_forward}
  grab: {back: tb - 5, forward: tf - 30}
  scoop: {back: tb - 30, forward: tf + 10}
  pour: {back: tb + 15, forward: tf - 30}
  place: {back: tb, forward: tf - 30}
history:
  delay: after_window               # forward + 1 per event, as the reference's forward_steps map
write_order: declared
missing: warn                       # the reference prints MISSING and keeps the episode
profiles:
  function_defaults:
    description: the labeler function's own transition_back default (5) instead of the CLI's (1)
    params: {tb: 5}
  paper:
    description: the paper appendix prompt - every window 5 before / 20 after, scoop at the last frame of the 40-frame window
    params: {scoop_anchor: 39}
    windows:
      tap: {back: 5, forward: 20}
      grab: {back: 5, forward: 20}
      scoop: {back: 5, forward: 20}
      pour: {back: 5, forward: 20}
      place: {back: 5, forward: 20}
