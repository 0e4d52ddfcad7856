"""Fuzz targets for the three input surfaces of the companion: MAVLink ingest, the tracks decoder and the
configuration loaders.

Each target module has ``fuzz_one(data: bytes)`` (atheris and the seeded random runner, ``fuzz/run.py``) that turns
arbitrary bytes into a structured input and checks the target's properties, raising ``AssertionError`` (or the
escaped exception) on a violation. ``tests/test_fuzz.py`` drives the same checks from hypothesis strategies.
"""
