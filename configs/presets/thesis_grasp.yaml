# The thesis' straight-finger grasp (Figure 37, eq. 4.9): MCP 0..90 deg, PIP and DIP -10..10 deg,
# the same for every finger, and the 5 mm sweep. Only valid while the fingers stay straight.
hand:
  joint_limits_deg:
    thumb:  [[0, 90], [-10, 10], [-10, 10]]
    index:  [[0, 90], [-10, 10], [-10, 10]]
    middle: [[0, 90], [-10, 10], [-10, 10]]
    ring:   [[0, 90], [-10, 10], [-10, 10]]
    little: [[0, 90], [-10, 10], [-10, 10]]
lifting:
  method: itp-sweep
filter:
  zero_phase: false
