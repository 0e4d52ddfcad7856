"""The validations' argument parser: it fails with one clear line and exit status 2, as ``companion``'s own."""

from __future__ import annotations

import argparse


class OneLineParser(argparse.ArgumentParser):
    """argparse that fails with one clear line and exit status 2 (as ``companion``'s own)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")
