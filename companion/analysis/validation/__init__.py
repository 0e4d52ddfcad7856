"""Validation on real sensor data, side by side with a peer filter."""
