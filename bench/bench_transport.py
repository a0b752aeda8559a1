"""The floor under a distributed lockstep tick: the same traffic with no algorithm.

A hub (standing in for the world) and N echo processes (standing in for the agents),
each an asyncio process with its own Zenoh client session through one embedded router,
all started like antiflock's own processes (``ProcessGroup``, one Zenoh runtime thread,
the same event loop) and using the product's bus layer and key expressions. Per round the hub puts one
message on each echo's tick key and waits for all N answers on their command keys —
the message pattern of a lockstep tick: one message down and one up per agent, each
through the router. Payload sizes are those of a tick message and a command at N = 5.

Each echo can spend a fixed amount of work per answer (``--work-us``), calibrated here
to take that long back to back before the processes start: ``python`` is an interpreter
loop, ``numpy`` arithmetic over six 80×80 grids. The thread CPU time the same work takes
during the rounds is printed beside it. ``--layouts fixed,random`` runs every case with
the children's address-space layout randomised (the default) and fixed (the
benchmarking switch, ``deploy.procs.fixed_layout``).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

TICK_BYTES = 200  # a schema-2 tick message at N = 5 (pose and a couple of beacons)
COMMAND_BYTES = 160  # a command with its beacon and a typical delta
WARMUP = 50


def _python_work(n: int) -> int:
    acc = 0
    for i in range(n):
        acc = (acc + i * i) % 1_000_003
    return acc


class _GridWork:
    """Array work shaped like a decision step's: element-wise arithmetic over a handful of
    80×80 grids and a reduction, ``n`` times."""

    def __init__(self) -> None:
        import numpy as np

        rng = np.random.default_rng(0)
        self.a = [rng.random((80, 80)) for _ in range(6)]
        self.out = np.empty((80, 80))

    def __call__(self, n: int) -> int:
        import numpy as np

        best = 0
        for _ in range(n):
            np.multiply(self.a[0], self.a[1], out=self.out)
            self.out += self.a[2]
            np.subtract(self.out, self.a[3], out=self.out)
            np.maximum(self.out, self.a[4], out=self.out)
            self.out *= self.a[5]
            best = int(self.out.argmax())
        return best


def _work(kind: str) -> Callable[[int], int]:
    return _python_work if kind == "python" else _GridWork()


def _calibrate(work_us: float, kind: str) -> int:
    """Iterations of ``kind`` that take ``work_us`` back to back in this (quiet) process."""
    if work_us <= 0:
        return 0
    work, n = _work(kind), 1
    while True:
        t0 = time.thread_time()
        work(n)
        dt = time.thread_time() - t0
        if dt > 0.05:
            return max(1, int(n * work_us * 1e-6 / dt))
        n *= 2


async def _echo(args: argparse.Namespace) -> None:
    from antiflock_agents.bus import BoundedQueue, Received, ZenohBus, zenoh_config
    from antiflock_agents.keys import RunKeys

    work, iterations = _work(args.kind), args.iterations
    keys = RunKeys(args.run_id)
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    work_s, rounds = 0.0, 0
    async with ZenohBus(zenoh_config(connect=[args.endpoint])) as bus:
        q: BoundedQueue[Received] = BoundedQueue(256)
        bus.subscribe(keys.tick(args.uav), q)
        pub = bus.publisher(keys.command(args.uav), "application/msgpack")
        bus.token(keys.agent_alive(args.uav, bus.zid))
        reply = bytes(COMMAND_BYTES)

        async def serve() -> None:
            nonlocal work_s, rounds
            while True:
                await q.get()
                t0 = time.thread_time()
                work(iterations)
                work_s += time.thread_time() - t0
                rounds += 1
                pub.put(reply)

        task = asyncio.create_task(serve())
        await stop.wait()
        task.cancel()
    print(f"WORK {1e6 * work_s / max(rounds, 1):.1f}", flush=True)


async def _hub(args: argparse.Namespace) -> None:
    from antiflock_agents.bus import BoundedQueue, LivelinessChange, Received, ZenohBus, zenoh_config
    from antiflock_agents.keys import RunKeys

    keys, n = RunKeys(args.run_id), args.n
    async with ZenohBus(zenoh_config(connect=[args.endpoint])) as bus:
        alive: BoundedQueue[LivelinessChange] = BoundedQueue(1024)
        bus.watch_liveliness(keys.all_agents_alive, alive)
        answers: BoundedQueue[Received] = BoundedQueue(1024)
        bus.subscribe(keys.all_commands, answers)
        pubs = [bus.publisher(keys.tick(i), "application/msgpack") for i in range(n)]
        seen: set[str] = set()
        while len(seen) < n:
            item = await asyncio.wait_for(alive.get(), 30)
            if item.alive:
                seen.add(item.key)
        payload = bytes(TICK_BYTES)
        cpu0, t0 = 0.0, 0.0
        for r in range(args.rounds + WARMUP):
            if r == WARMUP:
                print("GO", flush=True)
                cpu0, t0 = time.process_time(), time.perf_counter()
            for p in pubs:
                p.put(payload)
            for _ in range(n):
                await asyncio.wait_for(answers.get(), 10)
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    print(f"RESULT {wall} {cpu}", flush=True)


def _measure(n: int, rounds: int, work_us: float, kind: str, layout: str) -> dict[str, float]:
    from deploy.launcher import make_run_id, start_router
    from deploy.procs import ProcessGroup, cpu_seconds

    iterations = _calibrate(work_us, kind)
    run_id = make_run_id()
    me = [sys.executable, __file__, "--endpoint"]
    with tempfile.TemporaryDirectory() as tmp, ProcessGroup(Path(tmp), fixed_layout=layout == "fixed") as pg:
        ep = start_router(pg)
        echoes = [pg.start(f"echo-{i}", [*me, ep, "--role", "echo", "--run-id", run_id, "--uav", str(i),
                                         "--kind", kind, "--iterations", str(iterations)], pipe_stdout=True)
                  for i in range(n)]
        hub = pg.start("hub", [*me, ep, "--role", "hub", "--run-id", run_id, "--n", str(n),
                               "--rounds", str(rounds)], pipe_stdout=True)
        others = [pg.children[0], *echoes]
        # CPU of router and echoes over the measured rounds: from the end of the
        # warm-up (start-up not counted) to the hub's result
        hub.wait_line(lambda s: s == "GO", 120)
        before = [cpu_seconds(c.pid) or 0.0 for c in others]
        _, wall_s, hub_cpu_s = hub.wait_line(lambda s: s.startswith("RESULT"), 300).split()
        after = [cpu_seconds(c.pid) or 0.0 for c in others]
        for c in echoes:
            c.popen.send_signal(signal.SIGTERM)
        work = [float(c.wait_line(lambda s: s.startswith("WORK"), 10).split()[1]) for c in echoes]
    wall = float(wall_s)
    used = [a - b for a, b in zip(after, before, strict=True)]
    return {"rounds_s": rounds / wall, "ms_round": 1000 * wall / rounds, "hub_ms": 1000 * float(hub_cpu_s) / rounds,
            "router_ms": 1000 * used[0] / rounds, "echo_ms": 1000 * sum(used[1:]) / rounds / n,
            "work_us": sum(work) / len(work)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--role", choices=["bench", "hub", "echo"], default="bench")
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--run-id", help=argparse.SUPPRESS)
    ap.add_argument("--uav", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=5, help=argparse.SUPPRESS)
    ap.add_argument("--kind", default="python", help=argparse.SUPPRESS)
    ap.add_argument("--iterations", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--sizes", default="5")
    ap.add_argument("--rounds", type=int, default=3000)
    ap.add_argument("--work-us", default="0,127", help="comma-separated work per answer in µs (127: an agent's "
                                                       "decision step inside the single-process engine)")
    ap.add_argument("--work-kind", default="python,numpy")
    ap.add_argument("--layouts", default="random,fixed")
    args = ap.parse_args()
    from deploy.environment import run_async, zenoh_runtime  # as antiflock's own agents and worlds run

    if args.role != "bench":  # the hub and the echoes: an agent's runtime (the router gets its own)
        os.environ.setdefault("ZENOH_RUNTIME", zenoh_runtime("agent"))

    if args.role == "echo":
        run_async(_echo(args))
        return
    if args.role == "hub":
        run_async(_hub(args))
        return
    from bench._common import machine, table

    kinds = args.work_kind.split(",")
    cases = [(0.0, "none")] + [(float(w), k) for w in args.work_us.split(",") if float(w) > 0 for k in kinds]
    rows: list[list[object]] = []
    for n in [int(v) for v in args.sizes.split(",")]:
        for w, kind in cases:
            for layout in args.layouts.split(","):
                m = _measure(n, args.rounds, w, kind, layout)
                rows.append([n, kind, layout, f"{w:g}", f"{m['work_us']:.0f}", f"{m['rounds_s']:.0f}",
                             f"{m['ms_round']:.3f}", f"{m['hub_ms']:.3f}", f"{m['router_ms']:.3f}",
                             f"{m['echo_ms']:.3f}"])
    print(f"# lockstep traffic without the algorithm, {args.rounds} rounds — {machine()}")
    print(table(["N", "work", "layout", "work µs (calibrated)", "work µs (in rounds)", "rounds/s", "ms/round",
                 "hub cpu ms/round", "router cpu ms/round", "echo cpu ms/round (each)"], rows))


if __name__ == "__main__":
    main()
