# BeanScoop (xArm, code id mem8). Follows the reference labeler `xarm8` in
# unimem-vla-openpi examples/xarm/label_dataset_xarm.py (CLI defaults).
# Code vs docstring: the docstring calls the scoop the "minimum pitch"; the code uses the
# minimum z in the scoop zone plus 30 frames, and so does this file.
# Trigger sequence 0,1,2,1,2,1,2,3; windows are written in that order (not sorted).
task: BeanScoop
description: Pick up the spoon, scoop and pour beans three times, place the spoon.
reference: losterberg3/unimem-vla-openpi examples/xarm/label_dataset_xarm.py xarm8
signals:
  grip: gripper
  y: mm
  z: mm
  roll: deg
params:
  tb: 1
  tf: 50
  history_delay: 51
  close_threshold: 0.25
  pour_roll_max: 145       # roll < radians(145)
  pour_y_max: -200         # y < -200 mm
  scoop_offset: 30         # SCOOP_COMPLETION_OFFSET
events:
  - {id: 0, name: grab, phrase: picked up spoon}
  - {id: 1, name: scoop, phrase: scooped beans}
  - {id: 2, name: pour, phrase: poured beans}
  - {id: 3, name: place, phrase: placed spoon}
steps:
  closes:
    threshold_crossings: {signal: grip, threshold: close_threshold, edge: close}
  opens:
    threshold_crossings: {signal: grip, threshold: close_threshold, edge: open}
  grab:
    plateau: {signal: grip, from: "closes[0]", length: 60, tol: 0.01}
  pour_groups:                       # POUR_GAP = 30, first 3 groups
    mask_groups:
      from: coalesce(grab, 0)        # the reference falls back to frame 0 without a grab
      where:
        - {signal: roll, lt: pour_roll_max}
        - {signal: y, lt: pour_y_max}
      gap: 30
  cycles:
    repeat:
      over: pour_groups
      count: 3                       # the first 3 groups; missing ones are padded with "not found"
      carry:
        prev: {init: "coalesce(grab, 0)", next: item.end}
      steps:
        scoop_low:                   # scoop zone: -150 < y < -10 (strict)
          argmin:
            signal: z
            from: prev
            to: item.start
            where: [{signal: y, gt: -150, lt: -10}]
        scoop:
          frame: min(scoop_low + scoop_offset, item.start - 1)
        pour:
          argmin: {signal: roll, from: item.start, to: item.end + 1}
  place:
    first_of: {list: opens, from: "coalesce(last(cycles.pour), grab, 0) + 1"}
emit:
  - {event: grab, at: grab}
  - interleave:
      - {event: scoop, at: cycles.scoop}
      - {event: pour, at: cycles.pour}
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
