# The thesis' trajectory stage (section 4.3): position from keypoint 5, orientation from the
# triple 0, 9, 12, a causal Butterworth low-pass of order 6 at 1 Hz (scipy lfilter) on the
# uniform clock. Lags the motion by ~0.6 s and removes what is faster than 1 Hz; kept for
# comparison with the thesis. The zero-phase version: filter.zero_phase: true.
trajectory:
  position: keypoint
  position_keypoint: 5
  orientation_method: triple
  orientation_keypoints: [0, 9, 12]
filter:
  method: butterworth
  order: 6
  cutoff_hz: 1.0
  zero_phase: false
lifting:
  method: itp-sweep        # ITP with the 5 mm candidate sweep (thesis 4.3.1)
