"""Adapters between the outside world (MAVLink, Zenoh, MCAP) and the pure navigation core.

They are thin and they are the only place where units are converted.
"""
