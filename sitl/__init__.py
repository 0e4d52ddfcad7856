"""Mock autopilot: truth trajectories, IMU/GPS/camera error models and scenarios (docs/design.md §1, §4)."""
