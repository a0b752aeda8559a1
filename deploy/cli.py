"""The ``antiflock`` command line."""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from antiflock_agents.errors import ConfigError
from antiflock_agents.params import Params
from antiflock_agents.policy import POLICIES
from sim_world.metrics import TickMetrics
from sim_world.mission import PAPER_OBSTACLES, MissionSpec

__all__ = ["main"]


def _kv(text: str) -> tuple[str, str]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    return k.strip(), v.strip()


class Progress:
    """One self-overwriting line on a terminal; a line every 10% otherwise."""

    def __init__(self, stream=sys.stderr, target: float = 0.99) -> None:  # type: ignore[no-untyped-def]
        self.stream = stream
        self.tty = stream.isatty()
        self.last = 0.0
        self.next_mark = 0.1
        self.target = target

    def __call__(self, m: TickMetrics) -> None:
        now = time.monotonic()
        if self.tty:
            if now - self.last >= 0.2:
                self.last = now
                self.stream.write(f"\r  t={m.t:7.1f} s  AC={100 * m.coverage:6.2f}%  inst={100 * m.instantaneous:5.1f}%"
                                  f"  alive={m.alive}  ")
                self.stream.flush()
        elif m.coverage >= self.next_mark:
            self.stream.write(f"  t={m.t:7.1f} s  AC={100 * m.coverage:6.2f}%\n")
            self.next_mark = min(self.next_mark + 0.1, self.target)
            if m.coverage >= self.target:
                self.next_mark = 2.0

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")


def _spec_from_args(a: argparse.Namespace) -> MissionSpec:
    params = Params().with_overrides(dict(a.set or []))
    return MissionSpec(
        params=params, uavs=a.uavs, seed=a.seed, duration_s=a.duration,
        stop_coverage=None if a.target <= 0 else a.target,
        obstacles=PAPER_OBSTACLES if a.obstacles == "paper" else (),
        policies=(a.policy,), name="paper-obstacles" if a.obstacles == "paper" else "paper")


def cmd_run(a: argparse.Namespace) -> int:
    from sim_world.engine import InprocEngine

    from .plots import plot_run

    try:
        spec = _spec_from_args(a)
    except ConfigError as exc:
        print(f"antiflock: error: {exc}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else Path("runs") / (
        _dt.datetime.now().strftime("%Y%m%d-%H%M%S") + f"-{spec.name}-n{spec.uavs}-s{spec.seed}-{a.engine}")
    print(f"antiflock: {spec.uavs} UAVs, seed {spec.seed}, engine {a.engine}, writing {out}/", file=sys.stderr)
    prog = Progress(target=spec.stop_coverage or 1.0)
    result = InprocEngine(spec, out=out, progress=None if a.quiet else prog).run()
    prog.done()
    if not a.no_plots:
        plot_run(out)
    s = result.summary
    t99 = f"{s['t99_s']:.1f} s" if s["t99_s"] is not None else "not reached"
    print(f"antiflock: coverage {100 * s['coverage_final']:.2f}% after {s['sim_time_s']:.1f} s simulated "
          f"({s['wall_s']:.1f} s wall); t99 {t99}; out of area {s['out_of_area_s']:.1f} s; "
          f"obstacle intrusions {s['obstacle_intrusions']}", file=sys.stderr)
    print(str(out))
    return 0


def cmd_params(a: argparse.Namespace) -> int:
    if a.json:
        print(json.dumps(Params().to_dict(), indent=2))
        return 0
    for name, (default, doc) in Params.describe().items():
        print(f"{name:16} {default!s:>8}  {doc}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="antiflock", description="Distributed anti-flocking UAV coverage.")
    sub = ap.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a mission and write a run directory")
    r.add_argument("--engine", choices=["inproc"], default="inproc",
                   help="inproc: every UAV in this process with an ideal radio")
    r.add_argument("--uavs", type=int, default=5, help="swarm size (default 5)")
    r.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    r.add_argument("--duration", type=float, default=1200.0, help="simulated seconds at most (default 1200)")
    r.add_argument("--target", type=float, default=0.99,
                   help="stop at this cumulative coverage (default 0.99; 0 runs the whole duration)")
    r.add_argument("--policy", choices=POLICIES, default="antiflock", help="policy of every UAV")
    r.add_argument("--obstacles", choices=["none", "paper"], default="none",
                   help="paper: the three obstacles of §4.3")
    r.add_argument("--set", action="append", type=_kv, metavar="NAME=VALUE",
                   help="override a parameter (see `antiflock params`); repeatable")
    r.add_argument("--out", help="run directory (default runs/<timestamp>-…)")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    r.add_argument("--quiet", action="store_true", help="no progress line")
    r.set_defaults(func=cmd_run)

    p = sub.add_parser("params", help="list the parameters and their defaults")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_params)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
