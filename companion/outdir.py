"""Output directories of the command-line tools (experiment, validations): created, or one clear line."""

from __future__ import annotations

import sys
from pathlib import Path


def make_out_dir(path: Path, prog: str = "companion") -> bool:
    """Create an output directory (and its parents); on failure one line on stderr and False (exit status 2)."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"{prog}: error: cannot create {path}: {e.strerror}", file=sys.stderr)
        return False
    return True
