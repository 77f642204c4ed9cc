# Settings of `tensorpipe simulate` (tensorpipe/simulate/config.py, SimulationConfig).
# Units: metres, seconds, hertz, degrees, pixels as named. Every key is validated; unknown keys
# are an error. The values describe a plausible recording, not one the pipeline does well on:
# they were chosen from sensor/anatomy literature and the thesis, never tuned to the results.

motion: periodic            # traction | periodic | torsion (thesis Figure 56) | flap | grab | clap | shake (free hands)
hands: 2                    # moving hands: 1 = the right hand moves, the left holds still; 2 = both
duration_s: 15.0
seed: 0

scene:
  distance_m: 1.4           # camera to the grasp points (thesis working distance ~1-2 m)
  lateral_offset_m: 0.0     # shift of the person along the camera x axis
  height_m: 0.02            # grasp points below (+) / above (-) the optical axis
  hand_separation_m: 0.36   # distance between the two grasp points at rest
  body_behind_grasp_m: 0.38 # chest surface behind the grasp points
  wall_distance_m: 3.6      # background wall from the camera
  sway_m: 0.012             # slow random sway of the whole person (both hands)
  sway_period_s: 5.0

hand:
  bone_scale: 1.0           # whole-hand size relative to configs/default.yaml `hand:`
  person_scale_sd: 0.07     # this person's overall hand size: log-normal factor around bone_scale
  person_bone_sd: 0.12      # then every bone on its own: log-normal sd (real hands: ratios 0.69-1.38)
  bone_ratio_limits: [0.6, 1.5]  # anatomically possible bone / scaled-table ratios
  # grasp of thesis Figure 37: fingers nearly straight, flexed at the knuckles, thumb opposing
  mcp_flexion_deg: [40.0, 45.0, 48.0, 52.0]   # index, middle, ring, little
  pip_flexion_deg: [14.0, 16.0, 18.0, 20.0]
  dip_flexion_deg: [8.0, 9.0, 10.0, 12.0]
  flexion_variation_deg: 6.0   # slow changes of the grip during the movement
  metacarpal_splay_deg: [12.0, 0.0, -11.0, -22.0]
  # capsule radii: joint centre to skin (adult hands: 8-10 mm fingers, ~2 cm wrist/forearm)
  radius_proximal_m: 0.0095
  radius_middle_m: 0.0085
  radius_distal_m: 0.0078
  radius_thumb_m: [0.016, 0.0105, 0.0095, 0.0085]
  radius_metacarpal_m: 0.0125
  radius_carpal_m: 0.019
  radius_forearm_m: 0.028
  radius_upper_arm_m: 0.045
  forearm_length_m: 0.26

leather:
  width_m: 0.42
  height_m: 0.30
  thickness_m: 0.002
  top_margin_m: 0.10        # sheet top edge above the pinch point, along the grasped side edge
  side_margin_m: 0.04       # sheet side edge beyond the pinch point (outwards, towards the knuckles)
  marker_rows: 2            # ten markers, rows x columns (thesis Figure 53)
  marker_columns: 5

motions:
  traction_amplitude_m: 0.05    # each moving hand pulls outwards by this much
  traction_period_s: 3.5
  periodic_amplitude_m: 0.08    # alternating up/down of the hands
  periodic_depth_amplitude_m: 0.04
  periodic_period_s: 2.6
  torsion_amplitude_deg: 40.0   # opposite rotations about the axis between the hands
  torsion_period_s: 4.0

camera:
  calibration: null         # OpenCV YAML (iai_kinect2 calib_ir.yaml); null: thesis Kinect v2 intrinsics

timing:
  device_rate_hz: 30.0      # Kinect v2 depth stream
  jitter_s: 0.0015
  store_time_mean_s: 0.058  # storing one frame keeps the writer busy this long (thesis: ~15 fps stored)
  store_time_sd_s: 0.018
  stall_probability: 0.01   # per stored frame: the disk stalls
  stall_s: [0.15, 0.6]

depth:
  noise_at_1m_m: 0.0012     # ToF noise sigma at 1 m, growing with distance squared
  grazing_min_cos: 0.12     # surfaces seen flatter than this return no depth
  invalid_fraction: 0.004   # random dropouts
  flying_pixel_probability: 0.7  # edge pixels that return a mix of foreground and background
  edge_invalid_probability: 0.15 # edge pixels the sensor discards
  edge_threshold_m: 0.03
  skin_bias_m: 0.002        # ToF reads skin slightly too far (subsurface scattering)
  min_m: 0.5
  max_m: 4.5

detector:
  pixel_sigma_px: 1.6       # white keypoint noise
  correlated_sigma_px: 1.4  # slowly varying keypoint bias (AR(1))
  correlation: 0.85
  finger_sigma_px: 1.8      # one offset per finger shared by its joints (0.4..1 of it base..tip), AR(1)
  finger_correlation: 0.93  # frame-to-frame correlation of that offset (a finger drifts as a whole)
  finger_across_ratio: 0.5  # the offset across the finger is this fraction of the one along it
  finger_swap: 0.004        # per hand and frame: two neighbouring fingers' joints exchanged
  occluded_sigma_factor: 2.2
  drop_visible: 0.02
  drop_occluded: 0.12
  hand_drop: 0.03           # whole hand missing in a frame
  swap: 0.01                # left/right hand arrays swapped in a frame
  outlier: 0.01             # keypoints thrown 8-40 px away with a plausible confidence
  outlier_px: [8.0, 40.0]

vicon:
  rate_hz: 60.0
  clock_offset_s: 1.737     # vicon time = camera time + offset
  lead_s: 0.8               # vicon starts this much earlier and stops this much later
  noise_m: 0.0004
  gap_probability: 0.002    # per marker and sample: a gap starts (marker hidden)
  marker_radius_m: 0.007
  # Vicon world (Z up, origin on the floor at the volunteer's feet) <- camera: where the camera
  # stands and the world point its optical axis passes through (metres, Vicon frame)
  camera_position_m: [0.32, 2.75, 1.22]
  camera_look_at_m: [0.02, 1.0, 1.08]

leap:                       # `tensorpipe simulate --leap FILE`: a real Leap Motion recording as the scene
  distance_m: 1.2           # Kinect to the hand's mean palm position
  elevation_deg: 35.0       # the Kinect stands across the desk, raised: looks down at the hand by this much
  azimuth_deg: 0.0          # turned about the vertical (+: towards the person's right)
  start_s: 0.0              # use the recording from here ...
  duration_s: null          # ... for this long (null: to its end)
  shuffle: false            # true: each frame a pose from a pseudo-random time of that stretch (single
                            # poses, as an annotated pose set is, no motion between frames)
