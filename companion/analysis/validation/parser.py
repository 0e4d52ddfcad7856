"""The validations' argument parser: it fails with one clear line and exit status 2, as ``companion``'s own."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from companion.analysis.data import paths


class OneLineParser(argparse.ArgumentParser):
    """argparse that fails with one clear line and exit status 2 (as ``companion``'s own)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def data_dir(given: Path | None, dataset: str, files: tuple[str, ...], prog: str) -> Path | None:
    """The dataset's folder (``given``, else found as ``companion data where`` finds it) holding every one of
    ``files``; None after one line on stderr saying what is missing."""
    try:
        found = paths.given_or_found(given, dataset, files[0])
    except paths.DataNotFoundError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return None
    for name in files:
        if not (found / name).is_file():
            print(f"{prog}: error: {found / name} not found (run `make data`)", file=sys.stderr)
            return None
    return found
