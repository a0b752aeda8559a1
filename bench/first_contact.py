"""The first-contact bound of the safe policy (docs/safety.md): how close can the escape
discs of two UAVs get before they have heard each other?

Two UAVs are just out of radio range (distance Rc) at tick k0 − 1. With a radio latency of
L ticks neither knows of the other before its decision at k0 + L, so each takes L + 1
unchecked decisions (any turn rates, either side). The pair rule then needs their committed
discs at least ``separation`` apart. ``safety.first_contact_gap`` searches the smallest gap.

    python bench/first_contact.py [--max-latency 8] [--headings 48] [--set Rc=500 ...]
"""

from __future__ import annotations

import argparse
import time

from antiflock_agents.mission import MissionSpec
from antiflock_agents.safety import escape_radius, first_contact_gap
from deploy.settings import apply_settings, parse_text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-latency", type=int, default=8)
    ap.add_argument("--headings", type=int, default=48)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    a = ap.parse_args()
    p = apply_settings(MissionSpec(), [tuple(kv.split("=", 1)) for kv in a.set], parse=parse_text).params
    rho = escape_radius(p)
    print(f"Rc = {p.Rc:g} m, ρ = {rho:.2f} m, separation = {p.separation:g} m; Rc − 4ρ = {p.Rc - 4 * rho:.2f} m")
    print("latency L (ticks) | worst disc gap at the first checked decision (m) | holds")
    for L in range(1, a.max_latency + 1):
        t0 = time.perf_counter()
        g = first_contact_gap(p, L, a.headings)
        print(f"{L:17d} | {g:47.2f} | {'yes' if g >= p.separation else 'NO '}  ({time.perf_counter() - t0:.1f} s)",
              flush=True)


if __name__ == "__main__":
    main()
