"""Vision-aided GPS/INS companion service. The navigation math lives in :mod:`companion.nav`."""

__version__ = "0.1.0"
