"""Long fuzz runs of one target: ``python fuzz/run.py --target mavlink|tracks|config|recording --n 1000000``.

Engines: ``random`` (default): seeded random byte strings of a few lengths, each decoded by the target into a
structured input (reproducible: the same seed gives the same inputs); ``atheris``: coverage-guided (libFuzzer via
atheris, the companion and fuzz packages instrumented), ``--seed`` is libFuzzer's. A failing input is written to
``--crash-dir`` and its traceback printed; the exit status is then 1. ``--replay FILE...`` runs saved inputs.
Prints the inputs executed and inputs/s every ``--report-every`` inputs and at the end.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import random
import sys
import time
import traceback
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TARGETS = ("mavlink", "tracks", "config", "recording")
LENGTHS = {"mavlink": (16, 64, 128, 256, 512), "tracks": (8, 32, 128, 512), "config": (8, 32, 128, 512),
           "recording": (8, 32, 128, 512)}  # fmt: skip


def _target(name: str):
    return importlib.import_module(f"fuzz.{name}_target")


def _warm(mod) -> None:
    """Build the templates before timing starts (and, under atheris, before coverage is collected)."""
    if hasattr(mod, "IMU_MESSAGES"):
        for kind in mod.IMU_MESSAGES:
            for warm in (False, True):
                mod.template(kind, warm)
    elif hasattr(mod, "template"):
        mod.template()


class Meter:
    def __init__(self, target: str, engine: str, n: int, every: int) -> None:
        self.target, self.engine, self.n, self.every = target, engine, n, every
        self.count = 0
        self.t0 = time.perf_counter()

    def tick(self) -> None:
        self.count += 1
        if self.count % self.every == 0 or self.count == self.n:
            self.report(final=self.count == self.n)

    def report(self, final: bool = False) -> None:
        dt = time.perf_counter() - self.t0
        rate = self.count / dt if dt > 0 else 0.0
        tag = "done" if final else "progress"
        print(f"[fuzz {self.target}/{self.engine}] {tag}: {self.count} inputs in {dt:.1f} s, {rate:.1f} inputs/s",
              flush=True)  # fmt: skip


def _save(crash_dir: Path, target: str, data: bytes) -> Path:
    crash_dir.mkdir(parents=True, exist_ok=True)
    p = crash_dir / f"{target}-{hashlib.sha1(data).hexdigest()[:16]}.bin"
    p.write_bytes(data)
    return p


def run_random(mod, target: str, n: int, seed: int, every: int, crash_dir: Path, max_seconds: float) -> int:
    rng = random.Random(seed)
    lengths = LENGTHS[target]
    meter = Meter(target, f"random seed {seed}", n, every)
    deadline = time.perf_counter() + max_seconds
    for i in range(n):
        if i % 100 == 0 and time.perf_counter() > deadline:
            print(f"[fuzz {target}] time budget of {max_seconds:.0f} s reached before {n} inputs", flush=True)
            meter.report()
            return 0
        data = rng.randbytes(rng.choice(lengths))
        try:
            mod.fuzz_one(data)
        except Exception:
            meter.report()
            traceback.print_exc()
            print(f"failing input ({len(data)} bytes) saved to {_save(crash_dir, target, data)}", flush=True)
            return 1
        meter.tick()
    return 0


def run_atheris(
    target: str, n: int, seed: int, every: int, crash_dir: Path, max_len: int, corpus: list[str], max_seconds: float
) -> int:
    import atheris

    with atheris.instrument_imports(include=["companion", "fuzz"]):
        mod = _target(target)
    _warm(mod)
    meter = Meter(target, f"atheris seed {seed}", n, every)

    def one(data: bytes) -> None:
        mod.fuzz_one(data)
        meter.tick()

    crash_dir.mkdir(parents=True, exist_ok=True)
    args = [sys.argv[0], f"-atheris_runs={n + 1}", f"-seed={seed}", f"-max_len={max_len}",
            f"-artifact_prefix={crash_dir}/{target}-", "-print_final_stats=1",
            *([f"-max_total_time={int(max_seconds)}"] if max_seconds < float("inf") else []), *corpus]  # fmt: skip
    atheris.Setup(args, one)
    atheris.Fuzz()  # exits the process when done (or on a failure, after writing the input)
    return 0


def replay(mod, files: list[str]) -> int:
    bad = 0
    for f in files:
        try:
            mod.fuzz_one(Path(f).read_bytes())
            print(f"{f}: ok")
        except Exception:
            bad += 1
            print(f"{f}: FAILS")
            traceback.print_exc()
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", choices=TARGETS, required=True)
    ap.add_argument("--n", type=int, default=10_000, help="inputs to run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--engine", choices=("random", "atheris"), default="random")
    ap.add_argument("--max-len", type=int, default=512, help="atheris: longest input")
    ap.add_argument("--report-every", type=int, default=50_000)
    ap.add_argument("--max-seconds", type=float, default=float("inf"), help="stop after this long (a busy machine)")
    ap.add_argument("--crash-dir", type=Path, default=ROOT / "out" / "fuzz" / "crashes")
    ap.add_argument("--corpus", nargs="*", default=[], help="atheris: corpus directories")
    ap.add_argument("--replay", nargs="+", metavar="FILE", help="run saved inputs instead of fuzzing")
    a = ap.parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)  # numpy on extreme values: expected, and counted elsewhere
    from fuzz.common import quiet_logging

    with quiet_logging():
        if a.engine == "atheris" and not a.replay:
            return run_atheris(a.target, a.n, a.seed, a.report_every, a.crash_dir, a.max_len, a.corpus, a.max_seconds)
        mod = _target(a.target)
        if a.replay:
            return replay(mod, a.replay)
        _warm(mod)
        return run_random(mod, a.target, a.n, a.seed, a.report_every, a.crash_dir, a.max_seconds)


if __name__ == "__main__":
    sys.exit(main())
