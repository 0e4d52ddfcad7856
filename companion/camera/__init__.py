"""The camera worker (``companion camera``): frames in, feature tracks out on Zenoh (docs/design.md §5).

- :mod:`.model` — pinhole camera with optional radtan / equidistant distortion; pixels → normalized (u, v).
- :mod:`.tracker` — KLT tracker with bucketed detection and a forward–backward check; pure (no I/O).
- :mod:`.sources` — frames from V4L2, GStreamer, video files, image directories or the simulator.
- :mod:`.timemap` — host monotonic → autopilot clock from the offset file the service writes.
- :mod:`.config` — ``config/camera.toml`` onto dataclasses, validated.
- :mod:`.worker` — the loop: source → tracker → FeatureTracks on ``companion/<vehicle>/camera/tracks``.

Coordinates follow docs/design.md §2: camera frame c is OpenCV's (x right, y down, z along the optical axis), so
u = x/z grows to the right and v = y/z downwards; pixel (0, 0) is the centre of the top-left pixel.
"""
