"""Where the real recordings are: one lookup for the validations, the benchmarks and the tests.

A dataset folder (``euroc_v1_01``, ``rtk_drive``, ``mavlink``) is looked for, in this order, in

1. ``$COMPANION_DATA`` (a folder holding the dataset folders),
2. ``../shared/data`` beside the project checkout (the team's read-only copy),
3. the download cache that ``companion data fetch`` (``make data``) fills: ``$XDG_CACHE_HOME/companion/data``,
   else ``~/.cache/companion/data``.

The first root holding the dataset folder wins, so a user's own copy overrides the others.
"""

from __future__ import annotations

import os
from pathlib import Path

from companion import SOURCE_ROOT

PROJECT_ROOT = SOURCE_ROOT
DATASETS = ("euroc_v1_01", "rtk_drive", "mavlink")


class DataNotFoundError(FileNotFoundError):
    """A dataset (or one of its files) is in none of the roots; the message says where it looked and what to run."""


def cache_dir() -> Path:
    """The folder ``companion data fetch`` writes to by default."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "companion" / "data"


def roots() -> list[Path]:
    """The folders searched for datasets, first wins (see the module docstring)."""
    out: list[Path] = []
    env = os.environ.get("COMPANION_DATA")
    if env:
        out.append(Path(env).expanduser())
    out.append(PROJECT_ROOT.parent / "shared" / "data")
    out.append(cache_dir())
    return out


def find(*parts: str) -> Path | None:
    """The first existing ``root/parts...`` over :func:`roots`, or None."""
    for r in roots():
        p = r.joinpath(*parts)
        if p.exists():
            return p
    return None


def require(*parts: str) -> Path:
    """Like :func:`find`, but raises :class:`DataNotFoundError` naming every place looked in."""
    p = find(*parts)
    if p is None:
        where = ", ".join(str(r) for r in roots())
        raise DataNotFoundError(
            f"{'/'.join(parts)} not found in {where} (run `make data` or `companion data fetch`, "
            "or set COMPANION_DATA to a folder holding it)"
        )
    return p


def given_or_found(given: Path | None, name: str, probe: str) -> Path:
    """A command's ``--data`` folder when given, else the folder of dataset ``name`` where its file ``probe`` is
    found (raises :class:`DataNotFoundError`)."""
    return given if given is not None else require(name, probe).parent


def dataset_dir(name: str) -> Path:
    """The folder of dataset ``name`` where it is found, else where it would be in the first root (so that a
    command's ``--data`` default is a real path and its own "not found" check speaks)."""
    return find(name) or roots()[0] / name
