# Robot feasibility settings for `tensorpipe robot` (KUKA LBR iiwa 14 R820 + OnRobot RG2).
# Validated by tensorpipe/robot/config.py (RobotConfig); unknown keys are an error.
# Units: metres, degrees, seconds as named.

arm:
  model: iiwa14             # roboticstoolbox-python models.URDF.LBR() (ROS-Industrial kuka_experimental URDF)
  flange_link: tool0        # URDF frame on the media flange, 126 mm past the A6/A7 axis crossing
  # KUKA LBR iiwa 14 R820 data sheet (KUKA Roboter GmbH, "LBR iiwa", spec sheet / Sunrise
  # operating instructions): axis ranges and maximum axis speeds. The URDF shipped with
  # roboticstoolbox (rtbdata .../lbr_iiwa_14_r820_macro.xacro) states the same limits in radians
  # (2.9668 = 170 deg, 2.0942 = 120 deg, 3.0541 = 175 deg; 1.4834 = 85 deg/s, 1.7452 = 100 deg/s,
  # 1.3089 = 75 deg/s, 2.2688 = 130 deg/s, 2.356 = 135 deg/s); tests/robot checks they agree.
  joint_limits_deg: [[-170, 170], [-120, 120], [-170, 170], [-120, 120], [-170, 170], [-120, 120], [-175, 175]]
  velocity_limits_deg_s: [85, 85, 100, 75, 130, 135, 135]
  # KUKA publishes no axis acceleration limits for the iiwa. Conservative assumption, not a data
  # sheet value: every axis reaches its maximum speed in 0.5 s (a_max = 2 v_max per second).
  acceleration_limits_deg_s2: [170, 170, 200, 150, 260, 270, 270]
  limit_margin_deg: 2.0     # closer than this to a range end counts as "joint limit"
  # accelerations are mean values over this window (what a controller interpolating the samples
  # delivers); 0 = sample to sample, which reports every knot of a linearly upsampled trajectory
  acceleration_window_s: 0.1

tool:
  # OnRobot RG2 two-finger gripper (thesis Figure 3) on the flange. OnRobot RG2 data sheet:
  # overall length 213 mm from the mounting face to the finger tips (213 x 149 x 36 mm); the
  # grasp centre sits about 13 mm inside the tips, so the TCP is 200 mm along the flange z axis.
  # An adapter plate between the iiwa media flange and the RG2 adds its thickness here.
  name: OnRobot RG2
  xyz_m: [0.0, 0.0, 0.200]
  rpy_deg: [0.0, 0.0, 0.0]
  # rotation from the trajectory's hand frame to the TCP frame (z = approach direction between
  # the fingers). The hand frame (README "Hand frame", metadata.json frame.hand_frame): z distal
  # (wrist -> middle MCP), y palmar, x = y x z; the palm frame (default) and the thesis triple
  # (0, 9, 12) share these axes, so one value serves both
  hand_to_tool_rpy_deg: [0.0, 0.0, 0.0]

bases:
  # Robot base poses relative to the frame the trajectories are in (OUT/metadata.json `frame`).
  # Layout for the camera frame (OpenCV: x right, y down, z forward) and the demonstration of
  # `tensorpipe simulate` (grasp 1.4 m from the Kinect, hands 0.36 m apart, the person 0.38 m
  # behind the grasp): one arm per hand standing where the person's shoulders are, on a table
  # 0.55 m below the optical axis, 0.3 m behind the grasp and 0.5 m to the side, base z axis up
  # (camera -y), base y axis away from the camera: rpy [90, 0, 0] (R = Rz Ry Rx). The person faces
  # the camera, so their left hand is on the camera's +x side. Of the layouts tried on the
  # simulator's ground truth (x 0.3-0.5, y 0.5-0.55, z 1.6-1.85) this one had the fewest
  # joint-limit samples; measure your own cell and pass it with --base.
  frame: camera
  left:  {xyz_m: [0.5, 0.55, 1.7], rpy_deg: [90.0, 0.0, 0.0]}
  right: {xyz_m: [-0.5, 0.55, 1.7], rpy_deg: [90.0, 0.0, 0.0]}
  single: {xyz_m: [0.0, 0.55, 1.7], rpy_deg: [90.0, 0.0, 0.0]}   # used when only one hand has valid samples

ik:
  position_tolerance_m: 0.001      # FK check of every IK answer (rtb ik_* can report false success)
  orientation_tolerance_deg: 0.5
  iterations: 50                   # per search
  searches: 50                     # starts tried when the warm start fails (first start_deg, then random)
  candidates: 8                    # answers collected from those; the one clearest of the joint ranges wins
  start_deg: [0, 30, 0, -60, 0, 90, 0]   # first start pose (elbow bent, wrist bent)
  seed: 0                          # random starts are reproducible
  max_joint_step_deg: 30.0         # consecutive solutions further apart: a branch flip ("jump")
  # consecutive targets further apart than this are a discontinuity of the input ("target_jump",
  # e.g. a hand frame flipped by 180 degrees), reported instead of "jump": 30 degrees or 10 cm in
  # one sample is 3000 deg/s or 10 m/s at the 100 Hz output rate, 900 deg/s or 3 m/s at 30 Hz
  max_target_rotation_step_deg: 30.0
  max_target_position_step_m: 0.1
  # Redundancy resolution. The 7th joint leaves a circle of joint angles per pose (the elbow
  # swivel); a plain warm start drifts along it into a range end and then has to flip branch.
  # After every answer, up to null_space_steps self-motion steps (at most null_space_step_deg
  # each, pose held, FK-checked) move the joints out of the last null_space_influence_deg of
  # their ranges (gradient projection, Liegeois 1977).
  null_space_steps: 3
  null_space_influence_deg: 30.0
  null_space_step_deg: 2.0
  # Where the warm-started track still jumps or reaches a range end, the arm's other answers at
  # that sample are followed up to this many samples backwards and forwards, and the joint
  # sequence with the fewest jumps, then range-end samples, then joint motion is kept.
  repair_samples: 100
  # The first sample's answers (up to `candidates`) are each followed by plain warm starts for up
  # to this many samples; the track starts from the one that goes furthest before it breaks.
  start_lookahead_samples: 300

singularity:
  manipulability_min: 0.005        # Yoshikawa sqrt(det(J J^T)) of the 6x7 base Jacobian; the
                                   # stretched elbow (A4 = 3 deg) gives 0.003, typical poses 0.06

time_scaling:
  enabled: true
  # toppra: time-optimal path parametrisation (TOPP-RA, `toppra` package) under the joint speed and
  # acceleration limits, never faster than the demonstration; the stretch below then removes any
  # sample the finite-difference check still finds over a limit. stretch: only the local stretch.
  # Without the toppra package the stretch runs alone (feasibility.json says which ran).
  method: toppra
  max_iterations: 50               # passes; each stretch also changes its neighbours' accelerations (the demo's right arm needs 22)
  smoothing_samples: 5             # spread each local slow-down over this many samples

placement:
  enabled: false                   # --place switches it on
  step_m: 0.05
  range_m: 0.4                     # search translations within +-range on each axis
  max_candidates: 400
  check_samples: 40                # samples per candidate (subsampled), full check on the winner
  max_seconds: 120.0               # give up after this long (a failing sample costs a global IK search)

collision:
  enabled: true
  link_radius_m: 0.075             # iiwa link housings are ~150 mm across
  tool_radius_m: 0.05              # RG2 body
  time_tolerance_s: 0.005          # left/right samples closer than this are simultaneous

export:
  # header.frame_id of the ROS JointTrajectory: the arm's base link (root link of the URDF); the
  # Cartesian CSV is in this frame too
  frame_id: base_link
  # joint_a: joint_a1..joint_a7 (ROS-Industrial kuka_experimental, the URDF used here);
  # iiwa_joint: iiwa_joint_1..iiwa_joint_7 (iiwa_stack, lbr_fri_ros2_stack)
  joint_names: joint_a
  # Exported when the trajectory CSV has an `aperture` column (thumb tip to index tip, metres):
  # one finger joint of a two-finger gripper, linear in the aperture between these two points.
  # Defaults: the OnRobot RG2's finger opening in metres (0 to 110 mm stroke, data sheet).
  gripper:
    joint_name: finger_width
    aperture_closed_m: 0.02      # hand aperture at or below this: fingers closed
    aperture_open_m: 0.10        # at or above this: fingers fully open
    position_closed: 0.0
    position_open: 0.11
