"""``companion install-systemd``: the two systemd units and ``/etc/companion/*.toml``, for a drone's computer.

- ``/etc/systemd/system/companion.service`` and ``companion-camera.service`` from the repository's ``systemd/``,
  with ``ExecStart=`` pointing at the absolute path of the ``companion`` script that runs this command (so the
  units run the same virtual environment). Units are rewritten on every install; local changes belong in a
  drop-in (``systemctl edit companion``).
- ``/etc/companion/companion.toml`` and ``camera.toml`` from ``config/`` only when absent: an existing
  configuration is never overwritten.
- ``--profile NAME`` sets ``[filter.imu] profile`` in a newly written ``companion.toml`` (the IMU the filter
  assumes, companion/nav/imu_profiles.py); an unknown name is refused before anything is written.
- ``--dest DIR`` puts everything under DIR (a staging root, like DESTDIR: the paths inside the units stay
  ``/etc/companion/...``); ``--dry-run`` writes nothing and shows what would be written.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from companion import SOURCE_ROOT

UNITS = ("companion.service", "companion-camera.service")
CONFIGS = ("companion.toml", "camera.toml")
ROOT = SOURCE_ROOT
_EXEC = re.compile(r"^(ExecStart=[-@:+!]*)(\S*/companion)(?=\s|$)", re.MULTILINE)
_PROFILE = re.compile(r'^(profile\s*=\s*)"[^"]*"', re.MULTILINE)


class InstallError(Exception):
    pass


def companion_executable() -> Path:
    """The installed ``companion`` console script: beside the running interpreter (a virtual environment's
    bin/), else the script this process was started as. Symlinks are not resolved (a venv's python is one)."""
    beside = Path(sys.executable).parent / "companion"
    if beside.is_file():
        return beside.absolute()
    argv0 = Path(sys.argv[0])
    if argv0.name == "companion" and argv0.is_file():
        return argv0.absolute()
    raise InstallError(f"cannot find the installed `companion` script (looked in {beside.parent}); use --executable")


def render_unit(text: str, executable: Path | str) -> str:
    """The unit text with every ``ExecStart=.../companion`` executable replaced by ``executable``."""
    exe = str(executable)
    if re.search(r"\s", exe):
        raise InstallError(f"the executable path must not contain white space: {exe!r}")
    out, n = _EXEC.subn(lambda m: m.group(1) + exe, text)
    if n == 0:
        raise InstallError("no ExecStart=.../companion line in the unit")
    return out


def render_config(text: str, profile: str | None) -> str:
    """companion.toml with its ``[filter.imu] profile = "..."`` line set to ``profile`` (None: unchanged)."""
    from companion.nav.imu_profiles import PROFILES

    if profile is None:
        return text
    if profile not in PROFILES:
        raise InstallError(f"unknown IMU profile {profile!r} for --profile: one of {', '.join(PROFILES)}")
    out, n = _PROFILE.subn(lambda m: f'{m.group(1)}"{profile}"', text, count=1)
    if n == 0:
        raise InstallError('no `profile = "..."` line in config/companion.toml')
    return out


def _source(*parts: str) -> Path:
    p = ROOT.joinpath(*parts)
    if not p.is_file():
        raise InstallError(f"{p} not found: install-systemd works from a source checkout (pip install -e .)")
    return p


def install(dest: Path, executable: Path, dry_run: bool = False, out=print, profile: str | None = None) -> int:
    unit_dir = dest / "etc" / "systemd" / "system"
    conf_dir = dest / "etc" / "companion"
    planned: list[tuple[Path, str, str]] = []  # (path, text, what)
    for unit in UNITS:
        planned.append((unit_dir / unit, render_unit(_source("systemd", unit).read_text(), executable), "unit"))
    for conf in CONFIGS:
        text = _source("config", conf).read_text()
        planned.append((conf_dir / conf, render_config(text, profile) if conf == "companion.toml" else text, "config"))
    verb = "would write" if dry_run else "wrote"
    for path, text, what in planned:
        if what == "config" and path.exists():
            out(f"kept     {path} (exists; never overwritten)")
            if profile is not None and path.name == "companion.toml":
                out(f'           --profile {profile} not applied: set [filter.imu] profile = "{profile}" there')
            continue
        if not dry_run:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(path.name + ".tmp")
                tmp.write_text(text)
                tmp.replace(path)
            except OSError as e:
                raise InstallError(f"cannot write {path}: {e.strerror} (run as root, or use --dest DIR)") from None
        out(f"{verb:8} {path}")
        if what == "unit":
            for line in text.splitlines():
                if line.startswith("ExecStart="):
                    out(f"           {line}")
    exe = str(executable)
    if exe.startswith(("/root/", "/home/")):
        out(
            f"warning: {exe} is under a home directory; the units' dynamic user may not be allowed to reach it "
            "(home directories are often mode 0700): install into /opt/companion instead"
        )
    out("")
    out("next steps:")
    out('  1. edit /etc/companion/companion.toml: [link] url (e.g. "/dev/ttyAMA0") and baud, vehicle, [zenoh],')
    out("     [filter.imu] profile (the IMU the filter assumes; --profile NAME sets it at install)")
    out("     and /etc/companion/camera.toml: source (v4l2:/dev/video0 by default), intrinsics, vehicle")
    out("  2. sudo systemctl daemon-reload")
    out("  3. sudo systemctl enable --now --no-block companion.service companion-camera.service")
    out("     (--no-block: companion.service is started only once the autopilot is heard; without it")
    out("     systemctl waits for that)")
    out("  4. systemctl status companion companion-camera   # STATUS= shows the state, e.g. waiting for autopilot")
    out("     journalctl -u companion -u companion-camera -f")
    return 0


def run_install_systemd(args: argparse.Namespace) -> int:
    try:
        exe = Path(args.executable).absolute() if args.executable else companion_executable()
        if args.executable and not exe.is_file():
            raise InstallError(f"--executable {exe} is not a file")
        return install(Path(args.dest or "/"), exe, dry_run=args.dry_run, profile=getattr(args, "profile", None))
    except InstallError as e:
        print(f"companion: error: {e}", file=sys.stderr)
        return 2
