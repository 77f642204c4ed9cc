# Settings of `tensorpipe detect` (2D hand keypoints into SESSION/keypoints/<backend>.{npz,json}).
# Validated by tensorpipe/keypoints/detect.py (DetectConfig); unknown keys are an error.
# Units: pixels, seconds, hand sizes (box diagonals) as named.

backend: mediapipe          # mediapipe (embedded CPU) | openpose (pyopenpose) | openpose-json
outside_margin_px: 2.0      # a detector keypoint farther outside the image refuses that hand

openpose_json:              # files written by `openpose --hand --write_json DIR`
  coordinates: auto         # auto (manifest extra.openpose_coordinates, else registered) | registered | color
  match_by: index           # the file-name number is the frames.csv index | position (0-based row)
  person_rule: max_hand_confidence   # several people in a file: highest summed hand confidence | first
  outside_margin_px: 2.0
  recursive: true

openpose:                   # the thesis' flags (section 4.2)
  model_folder: ""          # OpenPose's models/ folder; "" = $OPENPOSE_MODELS
  hand: true
  hand_detector: 1          # hand boxes from the body keypoints
  hand_net_resolution: "-1x368"
  hand_scale_range: 0.4
  hand_scale_number: 6
  number_people_max: 1
  maximize_positives: false
  net_resolution: "-1x368"
  extra_flags: {}

mediapipe:                  # tracked as MediaPipe's video mode does (tensorpipe/keypoints/mediapipe_backend.py)
  image: auto               # auto: the 1920x1080 colour frame when stored (and calibrated) | registered | color
  model_complexity: 1       # 0 lite | 1 full (palm detector and landmark model)
  min_detection_confidence: 0.5   # palm detector score
  min_tracking_confidence: 0.5    # landmark model's hand presence; below it a tracked hand is lost
  camera_mirrored: false    # MediaPipe assumes selfie (mirrored) images; the Kinect as recorded is not
  max_num_hands: 2
  predict_motion: true      # move each tracked square by the hand's last displacement
  duplicate_overlap: 0.5    # two hands whose keypoint boxes overlap more (of the smaller) are one
  lost_crop_margin: 2.0     # a hand just lost: palm detector on a square this many times its last square
  search_tiles: 2           # a missing hand not found in the whole image: n x n overlapping tiles
  tile_overlap: 0.3
  lost_search_every: 2      # a hand that stays missing is searched for every n-th frame
  arm_seed: true            # a missing hand is first looked for at the end of its arm (MediaPipe pose, in the wheel)
  arm_retry_frames: 15      # after an arm search that found no hand, wait this many frames

tracking:                   # left/right consistency pass
  enabled: true
  max_gap_s: 0.5
  switch_margin: 0.5
  unknown_cost: 1.0
  duplicate_fraction: 0.35        # centres closer than this many hand sizes may be one hand reported twice ...
  duplicate_keypoint_fraction: 0.15  # ... when its keypoints (in order or mirrored) lie this close (median)
