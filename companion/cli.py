"""Command line: ``companion experiment paper`` (more subcommands arrive with the service)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


class _Parser(argparse.ArgumentParser):
    """argparse that fails with one clear line (not the usage block) and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="companion", description="Vision-aided GPS/INS companion for UAVs.")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    ex = sub.add_parser("experiment", help="reproduce an experiment")
    exs = ex.add_subparsers(dest="which", required=True, parser_class=_Parser)
    pe = exs.add_parser("paper", help="section 5 of the paper: level flight, 50 m, 11 m/s, 60 s")
    pe.add_argument("--out", type=Path, required=True, help="output directory")
    pe.add_argument("--no-vision", action="store_true", help="GPS/INS only (the paper's Fig. 6)")
    pe.add_argument("--seed", type=int, default=0, help="seed of the first run (default 0)")
    pe.add_argument("--runs", type=int, default=1, help="Monte Carlo runs (default 1)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.cmd == "experiment" and args.which == "paper":
        if args.runs < 1:
            print("companion: error: --runs must be at least 1", file=sys.stderr)
            return 2
        try:
            args.out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            print(f"companion: error: cannot create {args.out}: {e.strerror}", file=sys.stderr)
            return 2
        from companion.experiment import print_summary, run_experiment

        m = run_experiment(args.out, vision=not args.no_vision, seed=args.seed, runs=args.runs)
        print_summary(m)
        fig = "fig6.png" if args.no_vision else "fig7.png"
        print(f"wrote {args.out / 'metrics.json'}, {args.out / 'errors.csv'}, {args.out / fig}")
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
