# Settings of `tensorpipe evaluate` (tensorpipe/evaluate/config.py, EvaluateConfig).
# Every key is validated; unknown keys are an error. Units: seconds, hertz, millimetres as named.

markers:                    # position marker per hand (thesis 5.2, Figure 57)
  left: LFIN
  right: RFIN
segments:                   # Nexus "Segments" giving ground-truth orientation, first found wins
  left: [LHand, LHND]
  right: [RHand, RHND]
hand_frame_markers:         # else a frame from markers on the back of the hand (Plug-in Gait,
  left: [LWRB, LFIN, LWRA]  # thesis Figure 52): origin, z target, point in the x-z plane
  right: [RWRB, RFIN, RWRA]
remove_orientation_offset: true   # also report errors after removing the constant rotation between
                                  # the two hand-frame definitions (keypoints vs markers)
estimate_scale: false       # Umeyama scale; != 1 is a finding about depth calibration
plots: true
thesis_rate_hz: 60.0        # grid of the thesis' per-sample gradients (eq. 5.1, "m/δt"): the Vicon
                            # rate, which matches Table 7's maximum gradients; null = our samples

clock:
  method: registration      # registration: every offset on a 1/rate_hz grid is scored by the
                            # trimmed residual of ONE rigid fit of all hands' 3D positions, divided
                            # by the spread of the truth it pairs (a wrong offset of a near-periodic
                            # movement leaves sway, drift and the other hand unexplained; speed is
                            # rotation invariant and repeats every period). speed: the speed
                            # cross-correlation below (the earlier method)
  rate_hz: 60.0             # candidate spacing / speed grid, 60 Hz (Vicon rate in the thesis)
  max_offset_s: 10.0        # the clocks are not synchronised: search +-10 s
  min_overlap: 0.5          # speed: fraction of the shorter profile a lag must overlap
  keep_fraction: 0.8        # registration: each offset must pair this fraction of our samples and
                            # is scored on the best-fitting that many (least trimmed squares)
  max_samples: 400          # registration: our samples per hand scored at each offset (evenly spread)
  registration_margin: 0.05 # warn when the second-best offset's residual is within 5 % of the best
  candidate_separation_s: 0.5   # residual minima closer than this are one candidate (noise wiggles)
  interval_tolerance: 0.02  # report the interval of offsets scoring within 2 % of the best ...
  max_interval_s: 0.5       # ... and warn when it is wider than this (slow movement, noisy trajectory)
  # warn when the best offset leaves more than this fraction of what the median offset tried leaves
  # unexplained (a flat cost curve: a wrong offset explains the movement about as well)
  max_best_to_median: 0.5
  lever: true               # registration: where the truth has an orientation (segment or hand
                            # markers), its position marker is a point on the back of the hand a
                            # constant lever (estimated, hand frame) from the joint we track; without
                            # it every turn of the hand is a residual the fit trades against the clock
  lever_prior_m: 0.03       # registration: prior SD of each lever component (a marker 1-3 cm from
                            # the joint centre, thesis Figure 57); a hand that hardly turns keeps ~0
  refine_step_s: 0.002      # registration: the best candidate refined on this grid over one candidate
                            # step either side, same cost, truth interpolated (null: parabola only)
  smoothing_s: 0.1          # moving average over the speeds (differentiation amplifies jitter)
  refine: true              # speed: polish the lag by minimising the registered position RMSE
  refine_window_s: 0.1
  ranks: true               # speed: correlate speed ranks (Spearman): a few outlier jumps cannot dominate
  ambiguity_margin: 0.1     # speed: warn when a second peak scores within this of the best (periodic
                            # movements repeat their speed profile every period)
  min_correlation: 0.8      # speed: warn below this speed correlation (a clean recording reaches ~0.9)

registration:               # camera -> truth similarity (Umeyama), refitted on its inliers
  robust: true
  inlier_factor: 3.0        # inlier: residual <= 3 x median residual ...
  min_threshold_m: 0.01     # ... and never below 1 cm

dtw:
  max_samples: 1500
  window_s: 3.0

# Leather-surface orientation (thesis 5.3, Figures 53, 73-74). The thesis' figure places ten
# markers on the piece (the figure itself is not in the text we have); we read it as a 2 x 5 grid:
# LEA1..LEA5 along the top (grasped) edge from the volunteer's left hand to their right hand,
# LEA6..LEA10 below them in the same order. Each hand grasps a top corner. z is the tangent of the
# horizontal chain (towards the right hand), y of the vertical chain (down the piece), both at the
# grasp marker; x = y x z.
leather:
  order: 4                  # numpy.polyfit order (thesis); capped at valid markers - 1 per chain
  min_markers: 2
  position: ours            # alternative trajectory = our positions + surface orientation (thesis 5.3,
                            # as run on the robot); "marker": the grasp marker's position instead
  hands:
    right:
      horizontal: [LEA1, LEA2, LEA3, LEA4, LEA5]
      vertical: [LEA5, LEA10]
      horizontal_grasp: LEA5
      vertical_grasp: LEA5
      origin: LEA5
      horizontal_positions_mm: null   # material coordinates; null = evenly spaced
      vertical_positions_mm: null
    left:
      horizontal: [LEA1, LEA2, LEA3, LEA4, LEA5]
      vertical: [LEA1, LEA6]
      horizontal_grasp: LEA1
      vertical_grasp: LEA1
      origin: LEA1
      horizontal_positions_mm: null
      vertical_positions_mm: null
