"""Loaders for the real recordings in ``../shared/data`` (see its README), into plain arrays in SI units."""
