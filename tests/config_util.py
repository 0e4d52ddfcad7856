"""What the configuration tests share: the one-line error a loader gives for a bad file."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from companion.onboard.config import ConfigError


def config_error(tmp_path: Path, text: str, load: Callable[[Path], object]) -> str:
    """The message of the ``ConfigError`` that ``load`` raises for a file ``c.toml`` holding ``text``."""
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load(p)
    return str(e.value)
