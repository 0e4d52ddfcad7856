"""Mock autopilot: truth trajectories, IMU/GPS/camera error models and scenarios (DESIGN.md §1, §4)."""
