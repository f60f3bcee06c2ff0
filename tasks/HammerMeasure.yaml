# HammerMeasure (xArm, code id mem7). Follows the reference labeler `xarm7` in
# unimem-vla-openpi examples/xarm/label_dataset_xarm.py (CLI defaults).
# Events are sorted by trigger before windows are written, so a later event wins overlaps.
# `extend` searches x over [attach, region_end) (the code computes it only when attach < region_end).
task: HammerMeasure
description: Grab the tape measure, attach it to the hammer, extend and retract the tape, place the tape measure.
reference: losterberg3/unimem-vla-openpi examples/xarm/label_dataset_xarm.py xarm7
signals:
  grip: gripper
  x: mm
  y: mm
  z: mm
params:
  tb: 1
  tf: 50
  history_delay: 51       # HISTORY_DELAY_STEPS = FORWARD + 1; the CLI keeps 51 even if --transition-forward changes
  close_threshold: 0.25
  attach_z_max: 280       # ATTACH_Z_MAX_MM
  attach_min_drop: 5      # ATTACH_MIN_NEG_X_DROP_MM
events:
  - {id: 0, name: grab, phrase: grabbed tape measure}
  - {id: 1, name: attach, phrase: attached to hammer}
  - {id: 2, name: extend, phrase: extended tape}
  - {id: 3, name: retract, phrase: retracted tape}
  - {id: 4, name: place, phrase: placed tape measure}
steps:
  closes:
    threshold_crossings: {signal: grip, threshold: close_threshold, edge: close}
  opens:
    threshold_crossings: {signal: grip, threshold: close_threshold, edge: open}
  grab:
    plateau: {signal: grip, from: "closes[0]", length: 60, tol: 0.01}
  x_smooth:
    smooth: {signal: x, width: 5}
  dx:
    velocity: {signal: x_smooth}
  z_smooth:
    smooth: {signal: z, width: 5}
  y_thr:
    extremum_band: {signal: y, from: grab, extremum: min, band: 70}   # Y_NEAR_MIN_BAND_MM
  attach:
    run_start:
      from: grab
      where:
        - {signal: y, le: y_thr}
        - {signal: z, lt: attach_z_max}
      run: {signal: dx, lt: 0, length: 10}      # ATTACH_NEG_X_RUN: dx[i+1 ..= i+10] < 0
      net: {signal: x, drop: attach_min_drop}
  region_end:
    first_where:
      from: attach
      where: [{signal: y, gt: y_thr}]
      default: n - 1
  extend:
    argmin: {signal: x, from: attach, to: region_end}
  retract:
    rise_onset: {signal: z_smooth, from: extend, to: region_end + 1, min_rise: 20, base_band: 10, drop_tol: 8}
  place:
    first_of: {list: opens, from: extend + 1}
emit:
  - {event: grab, at: grab}
  - {event: attach, at: attach}
  - {event: extend, at: extend}
  - {event: retract, at: retract}
  - {event: place, at: place, optional: true}   # often absent in the reference data
expected_order: [{at: grab}, {at: attach}, {at: extend}, {at: retract}]   # not the place: often absent, and it may come before the retract
windows:
  default: {back: tb, forward: tf}
history:
  delay: history_delay
write_order: by_trigger
missing: warn
profiles:
  paper:
    description: the paper appendix prompt's window (5 before, 20 after), phrase right after it
    windows:
      default: {back: 5, forward: 20}
    history: {delay: 21}
