# Settings of `tensorpipe view`, `render` and `report` (tensorpipe/viz/config.py, VizConfig).
# Colours are [B, G, R] 0..255 as OpenCV draws them; lengths in metres, sizes in pixels.

hand_colors:                  # (left, right)
  left: [255, 160, 40]        # blue-ish
  right: [40, 120, 255]       # orange
axis_length_m: 0.05           # drawn length of each hand's orientation axes (x red, y green, z blue)

render:
  scale: 2                    # 512x424 registered frame -> 1024x848 video (legible labels)
  fps: null                   # null: every frame at its own timestamp (real time); a number: constant rate
  codec: libx264              # H.264 through PyAV (`av`, viz extra), which browsers play
  fourcc: mp4v                # only without PyAV: OpenCV's MPEG-4 Part 2 (browsers do not play it)
  joint_radius_px: 3
  bone_thickness_px: 2
  min_confidence: 0.1         # 2D keypoints below this are drawn hollow (not trusted)
  inset_fraction: 0.34        # 3D inset width as a fraction of the video width
  inset_view_deg: [-25.0, 35.0]  # elevation, azimuth of the inset's virtual camera around the hands
  stills: 4                   # evenly spaced PNG stills when no --frame is given

rerun:
  jpeg_quality: 90            # RGB is logged as JPEG (what the session stores), not raw pixels
  depth_every: 1              # log every n-th depth map (depth is 4x the size of the JPEG)

report:
  dpi: 100
  stills: 3                   # overlay stills embedded in the report when the session is readable
  max_json_rows: 200          # rows shown per generic JSON table (evaluation, robot)
  max_plots: 12               # evaluation plots (OUT/evaluation/plots/*.png) embedded at most
  max_video_mb: 40            # OUT/render/overlay.mp4 embedded up to this size, linked when larger
