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
  # tunable: `unimem label --fit MARKS` may move these within their range (docs/labeling.md)
  close_threshold: {value: 0.25, tunable: {min: 0.05, max: 0.75, step: 0.05}}   # GRIPPER_CLOSED_THRESHOLD
  plateau_length: {value: 60, tunable: {min: 10, max: 120, step: 10}}
  plateau_tol: {value: 0.01, tunable: {min: 0, max: 0.1, step: 0.005}}
  pitch_width: {value: 5, tunable: {min: 1, max: 15, step: 2}}
  scoop_width: {value: 40, tunable: {min: 20, max: 60, step: 5}}   # SCOOP_DETECT_WINDOW
  roll_std_max: {value: 5, tunable: {min: 1, max: 15, step: 1}}
  yaw_std_max: {value: 5, tunable: {min: 1, max: 15, step: 1}}
  scoop_z_max: {value: 255, tunable: {min: 220, max: 300, step: 5}}
  scoop_rising: {value: 24, tunable: {min: 10, max: 40, step: 2}}   # 60 % of the 40-frame window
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
    plateau: {signal: grip, from: grab_close, length: plateau_length, tol: plateau_tol}
  pitch_smooth:
    smooth: {signal: pitch, width: pitch_width}
  dpitch:
    velocity: {signal: pitch_smooth}
  scoop_window:                     # SCOOP_DETECT_WINDOW = 40
    sliding_window:
      from: grab + 10
      to: max(grab + 11, n - 45)
      width: scoop_width
      tests:
        - {signal: roll, stat: std, le: roll_std_max}
        - {signal: roll, stat: mean, within: [160, 200], either_sign: true}
        - {signal: yaw, stat: std, le: yaw_std_max}
        - {signal: z, stat: mean, le: scoop_z_max}
        - {signal: dpitch, stat: count_positive, ge: scoop_rising}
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
