"""Validation on real sensor data (issue 6), side by side with a peer filter."""
