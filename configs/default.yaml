# Default processing settings for `tensorpipe process`.
# Every key is validated by tensorpipe/config.py (ProcessingConfig); unknown keys are an error.
# Units: metres, seconds, hertz, degrees, pixels as named.

depth:
  min_m: 0.5                # Kinect v2 range, thesis Table 5
  max_m: 4.5
  window_px: 7              # window around each keypoint in the 512x424 registered frame
  surface_tolerance_m: 0.02 # depths this close to the nearest cluster form one surface
  min_surface_pixels: 3
  surface_offset_wrist_m: 0.02   # sensor sees skin: wrist centre ~2 cm behind the surface
  surface_offset_finger_m: 0.009 # finger joints: one finger radius (8-10 mm)
  surface_offset_mcp_m: 0.014    # MCP knuckles 5/9/13/17: mid-palm, half the hand thickness at the
                                 # metacarpal heads (~27-30 mm, ANSUR "hand thickness at metacarpale III")
  core_window_px: 3         # the keypoint's own surface: nearest surface of the centre 3x3 first,
                            # the full window only where the pixel missed the hand (0 = full window)
  core_max_behind_m: 0.05   # a core surface this far behind the window's nearest is the background
                            # past the hand (hand thickness 3-5 cm), not the keypoint's own surface

hand:
  source: >-
    Kinematic segment lengths (joint centre to joint centre, distal segment to the tip) from
    Buchholz, Armstrong & Goldstein 1992, "Anthropometric data for describing the kinematics of
    the human hand", Ergonomics 35(3):261-273, as fractions of hand length (index 0.265, 0.143,
    0.097; middle 0.277, 0.170, 0.108; ring 0.259, 0.165, 0.107; little 0.206, 0.117, 0.093;
    thumb metacarpal 0.251, proximal 0.196, distal 0.158), for an adult hand length of 0.19 m
    (distal wrist crease to the middle fingertip). OpenPose puts keypoint 0 at the wrist, i.e. the
    middle of the distal wrist crease, Buchholz's origin: the wrist->middle-MCP length is hand
    length minus the middle finger's segments (0.445 HL), the other MCPs sit proximally by their
    shorter metacarpals (index 0.374, middle 0.373, ring 0.336, little 0.295 HL) and laterally at
    the knuckle spacing (about 20 mm; index -21, ring +18, little +34 mm from the middle axis);
    the thumb CMC about 32 mm from the wrist centre, distally and radially.
  bone_lengths_m:            # wrist->base joint, then the three segments to the tip
    thumb:  [0.032, 0.048, 0.037, 0.030]
    index:  [0.088, 0.050, 0.027, 0.018]
    middle: [0.085, 0.053, 0.032, 0.021]
    ring:   [0.080, 0.049, 0.031, 0.020]
    little: [0.078, 0.039, 0.022, 0.018]
  joint_limits_deg:          # unsigned angle between consecutive links (thesis eq. 4.7) at the
    thumb:  [[0, 70], [0, 80], [0, 100]]     # 2nd, 3rd and 4th keypoint of each chain counting
                                             # the wrist (MCP, PIP, DIP; thumb CMC, MCP, IP);
    index:  [[0, 100], [0, 115], [0, 95]]    # anatomical ranges (active flexion + margin for
    middle: [[0, 100], [0, 115], [0, 95]]    # hyperextension, which the unsigned angle folds
    ring:   [[0, 100], [0, 115], [0, 95]]    # onto the positive side)
    little: [[0, 100], [0, 115], [0, 95]]

lifting:
  method: fit               # fit: the hand model fitted to all frames at once (kernels/handfit.py) |
                            # itp: thesis ITP, exact constraint solve | itp-sweep: thesis, 5 mm sweep |
                            # naive: the depth under every keypoint

fit:                        # hand-model fit (lifting.method: fit); noise scales in physical units
  pixel_sigma_px: 2.0       # 2D keypoint noise (detectors: 1-3 px in the 512x424 frame)
  depth_sigma_m: 0.01       # a surface that is the joint's own: ToF noise + skin-to-centre spread
  offset_sigma_m: 0.01      # a joint centre's systematic depth error for one person (skin-offset model,
                            # the detector's joint placement): limits how far bone lengths follow the data
  occluder_sigmas: 2.0      # a surface this many sigmas in front of the joint is an occluder: where the
                            # mixture's two densities meet, exp(-k^2/2) = p/(1-p) x sigma sqrt(2 pi) / range
                            # for a joint hidden with p ~ 0.3 (fingers over the palm) by a surface anywhere
                            # in a ~10 cm range in front: k ~ 2
  background_sigmas: 5.0    # ... this many behind it is the background past a thin finger
  bone_sigma_m: 0.004       # slack of a bone's length (detectors do not hit joint centres exactly)
  length_log_sigma: 0.15    # per-bone freedom around table x scale (real hands: 0.69-1.38 x table)
  scale_log_sigma: 0.15     # person's overall hand size (adult hand length 0.16-0.22 m)
  angle_sigma_deg: 5.0      # softness of hand.joint_limits_deg
  hyperextension_deg: 20.0  # fingers flex towards the palm; bends backwards beyond this are penalised
  acceleration_sigma_m_s2: 5.0   # floor of the Cauchy motion prior's scale; per hand the scale is the
                            # motion's RMS acceleration read off the detections (real Leap recordings
                            # at 15 Hz: median 1.3, p90 6 m/s^2; a 5 Hz flap of 3 cm: 30 m/s^2)
  palm_flatness_m: 0.006    # middle and ring knuckles near the plane of the wrist and the outer knuckles
                            # (transverse metacarpal arch: a few mm; more in a cupped hand; 0 = off)
  min_keypoints: 5          # a hand is fitted in a frame with this many 2D keypoints
  min_depths: 2             # ... and this many measured depths among them
  iterations: 80            # L-BFGS iterations of the final solve (the calibration solve: half); the
                            # motion prior couples frames, its slow temporal modes need them
  solver: lbfgs             # of the solves at fixed lengths: lbfgs (torch.optim.LBFGS, one line search over
                            # all hands) | batched (kernels/lbfgs.py, each hand its own history and step):
                            # the same joints offline in 1.7x the time (scripts/bench_fit_speed.py
                            # --fit-variant solver=batched); live's default (configs/live.yaml)
  far_wrist_start: true     # calibrate each hand also from its wrist behind the knuckles (a hand pointing
                            # at the camera hides the wrist behind its fingers, whose surface the wrist
                            # would start and stay on) and keep per hand the start with the lower energy
  length_iterations: 1      # rounds refining the lengths: a fit at frozen lengths, then the moments of
                            # the joints it places on their own surfaces (a joint hidden 1-3 cm behind
                            # a surface no longer counts); 0 = the first (lengths free) fit's moments
  length_tolerance_log: 0.01  # ... until no edge changes by more than this (log units, 1 %)
  chunk_frames: 1024        # frames solved at once; longer sessions in overlapping chunks
  chunk_overlap: 16

itp:                        # the thesis' ITP (lifting.method itp / itp-sweep)
  sweep_step_m: 0.005
  angle_margin_deg: 5.0
  min_confidence: 0.1
  depth_agreement_m: 0.015
  estimate_bone_lengths: true
  bone_length_model: scaled_prior  # scaled_prior: the hand model x one per-person factor (median ratio
                            # of the measured bones to the model; surface depths bias bones one by
                            # one, the median ratio is robust) | per_bone: each bone's own median
  gap_fill_max_s: 0.25      # fill a keypoint's 2D gap (linear in time) when the detections around it
                            # are <= this apart: chord error a w^2 dt^2 / 8 = 4 mm for an 8 cm, 2.6 s swing
  gap_fill_confidence_scale: 0.5  # filled keypoints: this x the lower neighbouring confidence

trajectory:
  position_keypoint: 5                # index MCP, rarely occluded (thesis)
  orientation_keypoints: [0, 9, 12]   # (origin o, z target b, plane point c): z = v(o,b), x = v(o,c) x v(o,b)
                                      # thesis' final choice (middle finger); its first was [5, 8, 17]
  orientation_outlier_window_s: 0.3   # a frame whose orientation disagrees with most valid frames within
                                      # this window is dropped before resampling (a one-frame flip); 0 = off
  max_turn_rate_deg_s: 360.0          # ... disagree: differ by more than noise + this rate x dt (a brisk
                                      # wrist turn; generous for an inspection)
  orientation_noise_deg: 60.0         # ... two good per-frame estimates differ by less (errors ~15-25 deg each)
  orientation_method: palm            # palm: the person's palm template (0, 1, 5, 9, 13, 17) fitted per frame by
                                      # weighted Kabsch; frame z wrist->middle MCP, y palmar normal, x = y x z
                                      # | triple: the frame of orientation_keypoints (thesis)
  position: keypoint                  # keypoint: position_keypoint | palm_centre: centre of the fitted palm

resample:                   # uniform clock from the real frame timestamps (not an assumed 15 Hz)
  rate_hz: null             # null: the session's nominal rate
  max_gap_s: 0.3            # gaps up to this are interpolated; longer ones stay invalid and split segments

filter:
  enabled: true
  method: rts               # rts: Kalman filter + Rauch-Tung-Striebel smoother on the real frame times
                            # (kernels/kalman.py) | one-euro: causal adaptive low-pass on the real frame
                            # times (kernels/one_euro.py; zero_phase does not apply) | butterworth:
                            # low-pass on the uniform clock | none
  zero_phase: true          # offline default (RTS smoother / forward-backward Butterworth); false = causal:
                            # the forward Kalman filter alone, or the thesis' lfilter (~0.6 s lag at 1 Hz)
  # rts: process noise from the physics of hand motion, not from any recording. A white-noise
  # process of RMS a and correlation time tau has PSD 2 a^2 tau. Brisk hand motion: acceleration
  # RMS ~5 m/s^2 (5 cm at 2 Hz peaks at 8 m/s^2) over tau ~ 1 / (2 pi 2 Hz) = 80 ms -> 4 m^2/s^3;
  # jerk RMS ~ a 2 pi f = 63 m/s^3 -> 600 m^2/s^5. Wrist turns: 60 deg at 1 Hz, angular
  # acceleration RMS ~30 rad/s^2 over tau ~ 0.1 s -> 150 rad^2/s^3; jerk ~270 rad/s^3 -> 15000.
  model: cv                 # cv: constant velocity (white acceleration) | ca: constant acceleration (white jerk)
  acceleration_psd: 4.0     # m^2/s^3 (cv; positions and aperture)
  jerk_psd: 600.0           # m^2/s^5 (ca)
  angular_acceleration_psd: 150.0  # rad^2/s^3 (cv; orientation, error state on SO(3))
  angular_jerk_psd: 15000.0 # rad^2/s^5 (ca)
  source_sigma_m:           # measurement sigma of a joint by its ITP source (kernels/itp.py), used only where
    measured: 0.006         # the lifting gives no per-joint joint_sigma_m (the fit and process always do):
    fused: 0.006            # Kinect v2 depth 2-3 mm at 1-1.5 m + keypoint 1.5 px (~4 mm laterally)
    constrained: 0.010      # + skin-to-centre offset ~3 mm; a chain-solved joint carries the bone
    wrist_from_palm: 0.015  # length and parent errors (~1 cm); fallbacks more
    closest_point: 0.02
    no_angle_candidate: 0.02
  outlier_gate: 16.3        # positions and aperture: a measurement this far from the prediction (normalised innovation squared,
                            # chi-square with 3 dof: p = 0.001 for a correct one) is a wrong joint, not
                            # motion: down-weighted by (NIS / gate)^2 (a real jump is still taken up
                            # within a few frames, no lock-out as with a hard reject); null = off
  psd_search: 30.0          # rts offline: the PSDs above are the middle of a log grid PSD/30 .. PSD*30 (9 values);
                            # per hand and session the one of highest likelihood is used (the measurement
                            # noise is the lifting's own, so the motion's strength is the free number); 1 = fixed
  noise_search: 10.0        # rts offline: the position sigma too, from the lifting's own down to sigma/10 (5 values),
                            # jointly with the PSDs: how much of the claimed noise is white (a smoother can average
                            # it) and how much is carried from frame to frame (motion to any smoother); the lifting's
                            # kept unless a likelihood-ratio test rejects it (p = 0.001); orientations keep the palm
                            # fit's sigma; 1 = as given
  line_test_p: 0.001         # rts offline: what the smoother removes from a hand's position (aperture, orientation) must look
                            # like the noise it assumed: where its residuals hold a line above that noise at
                            # this false-alarm probability (a motion no integrator chain predicts, e.g. a 3-4 Hz
                            # flap at ~12 stored frames/s, that the likelihood calls noise), each axis's PSD
                            # steps up the grid (then its noise scale down; orientation: its PSD only)
                            # until its residuals look like that noise alone; 0 = off
  # one-euro: cut-off 1 Hz at rest (jitter of ~6 mm at 30 Hz down to ~2 mm), rising with speed so that
  # brisk motion (0.3 m/s, 2.5 rad/s) is followed with a cut-off of ~5-6 Hz (first-order lag ~30 ms)
  one_euro_min_cutoff_hz: 1.0
  one_euro_beta: 15.0       # Hz per m/s (positions, aperture)
  one_euro_angular_beta: 2.0  # Hz per rad/s (orientation, on SO(3))
  one_euro_derivative_cutoff_hz: 1.0  # the speed estimate's cut-off (the authors' default)
  order: 6                  # butterworth (thesis)
  cutoff_hz: 1.0            # butterworth (thesis); must stay below half the resampling rate

upsample:
  rate_hz: 100.0            # output clock of the trajectory CSVs
  position_method: linear   # linear (thesis) | cubic; rotations always by slerp

gripper:                    # thumb-tip (4) to index-tip (8) aperture -> grasp state with hysteresis
  close_m: 0.035            # pinching a leather sheet: fingertip keypoints ~1-3 cm apart (finger pads)
  open_m: 0.05              # released: open again only above this (no chatter around one threshold)

output:
  camera_to_target: null    # 4x4 rigid transform camera -> target (e.g. a hand-eye calibration), metres
  frame_name: camera        # name of the target frame; must be set (e.g. robot_base) with camera_to_target

tracking:                   # left/right consistency of the 2D hands before lifting (keypoints from any
                            # source: OpenPose and the embedded detector both swap hands between frames)
  enabled: true
  max_gap_s: 0.5            # an identity unseen for longer has no position to compare with
  switch_margin: 0.5        # swap only when cheaper by this many hand sizes (distance to the last position)
  unknown_cost: 1.0         # cost of giving a hand an identity that has no recent position
  duplicate_fraction: 0.35  # centres closer than this many hand sizes may be one hand reported twice ...
  duplicate_keypoint_fraction: 0.15  # ... when its keypoints (in order or mirrored) lie this close (median)

batch_frames: 2048
