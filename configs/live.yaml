# Settings of `tensorpipe live` (validated by tensorpipe/live/settings.py; unknown keys are an error).
# Command-line flags override these. The processing settings (depth sampling, filter, palm frame,
# gripper) come from configs/default.yaml (or --config), with the causal filter (filter.zero_phase: false).

pipeline:
  queue_size: 1           # frames waiting in front of each stage; a full queue drops its oldest frame (counted)
  when_full: drop         # drop (live: latency stays bounded) | wait (a replay that must not lose frames)
  print_every_s: 1.0      # live latency / drop line on stderr; 0 = quiet
  torch_threads: 1        # intra-op threads per stage thread (the hands run on threads of their own)
  lift_process: true      # the online fit in a worker process of its own (tensorpipe/live/lift_process.py): its
                          # many short torch calls then do not wait for the other stages on the interpreter's
                          # lock; false: on the lift stage's thread
  switch_interval_s: 0.001  # how long a thread holds the GIL before another may take it (Python's default 0.005),
                          # for the run: while another stage holds it, the lift's many short torch calls each
                          # wait up to this long (scripts/bench_live.py --real-time-runs 3 --switch-interval S,
                          # with the calibration on a thread, in the same minutes: 231-241 of 301 poses sent at
                          # 0.005, 248-287 at 0.001; the shared machine's own swings are larger than that)

fit:                      # the online lifting fit (kernels.handfit.OnlineHandFit), per hand
  iterations: 15          # L-BFGS iterations per frame (warm started from the previous frame)
  solver: batched         # batched: each hand and start its own L-BFGS (history, step), one evaluation per
                          # iteration, the update compiled (kernels/lbfgs.py) | lbfgs: torch.optim.LBFGS over
                          # all of them (strong-Wolfe line search). 15 batched iterations took 0.91-0.97x the
                          # time of 10 lbfgs ones (the old default), their joints 0-1.4 mm nearer the offline
                          # fit; 12: 0.79-0.88x, 0.1-1.0 mm; 20: 1.15-1.21x, 0.4-2.5 mm (a simulated periodic
                          # scene and three Leap recordings; scripts/bench_live.py --fit-sweep
                          # 10x6x0:lbfgs,12x6x0,15x6x0,20x6x0 --only-sweep, docs/benchmarks.md "Live")
  window: 6               # frames solved together (motion prior); >= 3
  calibration_frames: 150 # frames with the hand seen before the bone lengths are fitted and frozen
  wrist_check_frames: 30  # frames after which the wrist start (behind the knuckles, or at its measured depth) is
                          # chosen early, once, by the calibration's two-start fit (a hand held out to the camera
                          # keeps the palm's mirror until then; ~1 s on the worker); 0 = at the calibration only
  lag: 0                  # frames a pose waits for (fixed lag); 1: each frame is also solved with the next one,
                          # its joints nearer the offline fit and the truth (scripts/bench_live.py --fit-sweep
                          # 10x6x0,10x6x1: 11.5 -> 10.5 mm and 16.8 -> 16.0 mm) one frame period (33 ms at
                          # 30 fps) later: camera to UDP p95 124 ms against the 100 ms target on 2 shared cores
  compile: true           # torch.compile the fit's energy for the window's shape, before the first frame (~20-60 s
                          # once per process; scripts/bench_live.py: the lift then takes ~12 ms a frame instead
                          # of ~60 ms); false: plain torch
  background: auto        # where the calibration fits (the wrist check, the lengths) run: auto = process where
                          # frames may be dropped, inline where the queues wait (--lossless: the step that
                          # completes the frames fits them, so a lossless replay gives the same poses on any
                          # machine) | process (a worker process of its own, started before the first frame: it
                          # shares only the cores) | thread (it shares the interpreter's lock: the lift's steps
                          # took 1.3-1.7x as long while it ran, against 0.5-1.4x with the process;
                          # scripts/bench_live.py --background thread|process) | inline
  background_nice: 19     # that process's niceness (0..19): at 19 the cores go to the live stages first and the
                          # calibration gets what is left (--background-nice N, in the same minutes: 271-273 of
                          # 301 poses sent and 106-107 ms p95 to UDP at 0, 292-299 and 71-83 ms at 10, 300 and
                          # 52-55 ms at 19); a machine whose cores the live stages fill calibrates late

palm:
  calibration_frames: 150 # complete palm frames the person's palm template is built from, then frozen
  min_frames: 5           # fewer complete palm frames: no orientation yet

udp:
  host: 127.0.0.1         # where the JSON lines go (--udp HOST:PORT)
  port: 5005

ros:
  node_name: handtraj_live
  topic_prefix: handtraj  # /handtraj/left/pose, /handtraj/right/pose (geometry_msgs/PoseStamped)
  frame_id: camera        # header.frame_id of the poses: the OpenCV camera frame (x right, y down, z forward)
  child_prefix: handtraj_ # TF child frames handtraj_left, handtraj_right

source:
  read_timeout_s: 0.25    # one device read waits at most this long
  device_timeout_s: 3.0   # no frame for this long: the device is gone
