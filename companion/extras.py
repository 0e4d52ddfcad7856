"""The optional ``[tools]`` extra (plotting, progress bars, MCAP reading, the peer filter): not installed on the
flight computer, so a command that needs it says so in one line instead of a traceback."""

from __future__ import annotations

import importlib.util
import sys

INSTALL = "pip install companion[tools]"


def missing(*modules: str) -> list[str]:
    """The top-level modules of ``modules`` that cannot be imported here (found without importing them)."""
    out = []
    for m in modules:
        try:
            found = importlib.util.find_spec(m) is not None
        except (ImportError, ValueError):  # a parent that fails to import; a module without a spec
            found = False
        if not found:
            out.append(m)
    return out


def need(what: str, *modules: str) -> str | None:
    """None when ``modules`` are all there, else the one-line reason ``what`` cannot be done."""
    gone = missing(*modules)
    return f"{what} needs {', '.join(gone)} ({INSTALL})" if gone else None


def require(what: str, *modules: str, prog: str = "companion") -> bool:
    """:func:`need`, printed as ``prog: error: ...`` on stderr; False (exit status 2) when something is missing."""
    why = need(what, *modules)
    if why is not None:
        print(f"{prog}: error: {why}", file=sys.stderr)
    return why is None
