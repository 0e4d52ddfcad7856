"""Vision-aided GPS/INS companion service.

The rooms (docs/layout.md): ``nav/`` the pure navigation core; ``adapters/`` the boundary (MAVLink, DataFlash, ULog,
tracks, Zenoh, sd_notify, signing: the only unit conversions); ``onboard/`` what runs on the flight computer
(service, ground-station endpoint, parameters, configuration); ``camera/`` the camera worker; ``record/`` recording
and replay; ``ground/`` the fleet viewer and router; ``analysis/`` experiments, validations, figures, the demo;
``cli.py`` the command line.
"""

from pathlib import Path

__version__ = "0.1.0"

# The source checkout (an editable install): its config/, systemd/ and data/ folders.
SOURCE_ROOT = Path(__file__).resolve().parents[1]
