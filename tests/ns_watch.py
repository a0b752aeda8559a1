"""Watch a run from inside a network namespace (test helper for tests/test_mesh.py).

``python -m tests.ns_watch ENDPOINT RUN_ID`` prints ``TICK <k>`` for each swarm telemetry
sample and ``EVENT <json>`` for each event the world publishes, one line each, flushed;
``READY`` once subscribed. Stops on SIGTERM.
"""

from __future__ import annotations

import asyncio
import json
import signal
import sys

from antiflock_agents.bus import BoundedQueue, Received, ZenohBus, zenoh_config
from antiflock_agents.keys import RunKeys


async def main(endpoint: str, run_id: str) -> None:
    keys = RunKeys(run_id)
    q: BoundedQueue[Received] = BoundedQueue(10_000)
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    async with ZenohBus(zenoh_config(connect=[endpoint])) as bus:
        bus.subscribe(keys.telemetry_swarm, q)
        bus.subscribe(keys.telemetry_events, q)
        print("READY", flush=True)

        async def pump() -> None:
            while True:
                r = await q.get()
                if r.key == keys.telemetry_swarm:
                    print(f"TICK {json.loads(r.payload)['tick']}", flush=True)
                else:
                    print(f"EVENT {r.payload.decode()}", flush=True)

        task = asyncio.create_task(pump())
        await stop.wait()
        task.cancel()


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1], sys.argv[2]))
