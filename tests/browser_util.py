"""A headless Chromium (Debian's package) driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``:
no port, no network): load a page, collect its console errors, exceptions and failed loads, take a screenshot."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

CANDIDATES = ("chromium", "chromium-headless-shell", "chromium-browser", "google-chrome")


def find_chromium() -> str | None:
    for name in CANDIDATES:
        p = shutil.which(name)
        if p:
            return p
    return None


class _Pipe:
    def __init__(self, exe: str, profile: str) -> None:
        # Chromium reads commands on fd 3 and writes replies on fd 4, each a JSON text ended by NUL.
        # Our ends stay non-inheritable (PEP 446); the child's are moved to 3 and 4 and made inheritable, and
        # close_fds=False keeps them across exec (it would close them after preexec_fn).
        to_r, self._to_w = os.pipe()
        self._from_r, from_w = os.pipe()

        def fds() -> None:
            a, b = os.dup(to_r), os.dup(from_w)  # neither is 3 or 4 then, so the dup2s cannot clobber each other
            os.dup2(a, 3)
            os.dup2(b, 4)
            os.set_inheritable(3, True)
            os.set_inheritable(4, True)

        args = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--remote-debugging-pipe", "--no-first-run",
                f"--user-data-dir={profile}", "--window-size=1400,2000", "about:blank"]  # fmt: skip
        self.proc = subprocess.Popen(args, preexec_fn=fds, close_fds=False, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)  # fmt: skip
        os.close(to_r)
        os.close(from_w)
        self._buf = b""
        self._id = 0
        self.events: list[dict] = []

    def send(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 60) -> dict:
        self._id += 1
        msg: dict = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._to_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in self._read():
                if m.get("id") == self._id:
                    if "error" in m:
                        raise RuntimeError(f"{method}: {m['error']}")
                    return m.get("result", {})
                self.events.append(m)
        raise TimeoutError(method)

    def wait_event(self, method: str, timeout: float = 60) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for i, m in enumerate(self.events):
                if m.get("method") == method:
                    return self.events.pop(i)
            self.events.extend(self._read())
        raise TimeoutError(method)

    def _read(self) -> list[dict]:
        import select

        r, _, _ = select.select([self._from_r], [], [], 0.5)
        if not r:
            return []
        chunk = os.read(self._from_r, 1 << 20)
        if not chunk:
            raise RuntimeError("chromium closed its DevTools pipe")
        self._buf += chunk
        *whole, self._buf = self._buf.split(b"\0")
        return [json.loads(w) for w in whole if w]

    def close(self) -> None:
        with contextlib.suppress(Exception):  # it may be gone already; the wait below ends it either way
            self.send("Browser.close", timeout=10)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._to_w)
        os.close(self._from_r)


def load_page(exe: str, page: Path, screenshot: Path) -> dict:
    """Loads ``page`` (a file), waits for its load event; returns its console errors, exceptions, failed loads,
    whether every image decoded and its text, and writes a full-page PNG screenshot."""
    with tempfile.TemporaryDirectory(prefix="companion-chromium-") as profile:
        b = _Pipe(exe, profile)
        try:
            target = b.send("Target.createTarget", {"url": "about:blank"})["targetId"]
            sid = b.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
            for domain in ("Page", "Runtime", "Log"):
                b.send(f"{domain}.enable", session=sid)
            b.send("Page.navigate", {"url": page.resolve().as_uri()}, session=sid)
            b.wait_event("Page.loadEventFired")
            check = "Array.from(document.images).map(i => i.complete && i.naturalWidth > 0)"
            images = b.send("Runtime.evaluate", {"expression": check, "returnByValue": True}, session=sid)
            text = b.send("Runtime.evaluate", {"expression": "document.body.innerText", "returnByValue": True},
                          session=sid)  # fmt: skip
            metrics = b.send("Page.getLayoutMetrics", session=sid)["cssContentSize"]
            shot = b.send("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True, "clip": {
                "x": 0, "y": 0, "width": metrics["width"], "height": min(metrics["height"], 8000), "scale": 0.5}},
                session=sid)  # fmt: skip
            screenshot.write_bytes(base64.b64decode(shot["data"]))
            errors = []
            for m in b.events:
                p = m.get("params", {})
                if m.get("method") == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                    errors.append("console: " + " ".join(str(a.get("value")) for a in p.get("args", [])))
                elif m.get("method") == "Runtime.exceptionThrown":
                    errors.append("exception: " + p.get("exceptionDetails", {}).get("text", ""))
                elif m.get("method") == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                    errors.append("log: " + p["entry"].get("text", "") + " " + p["entry"].get("url", ""))
            return {"errors": errors, "images": images["result"]["value"], "text": text["result"]["value"]}
        finally:
            b.close()
