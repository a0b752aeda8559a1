"""A TCP relay that delays every byte by a fixed time in each direction (test helper).

Stands in for ``tc netem delay`` on kernels without the netem qdisc:
``python tests/delay_relay.py LISTEN_HOST LISTEN_PORT TARGET_HOST TARGET_PORT DELAY_MS``.
Prints READY once listening; stops on SIGTERM.
"""

from __future__ import annotations

import asyncio
import signal
import sys


async def pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: float) -> None:
    loop = asyncio.get_running_loop()
    q: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

    async def send() -> None:
        while True:
            due, data = await q.get()
            if not data:
                writer.close()
                return
            await asyncio.sleep(max(0.0, due - loop.time()))
            writer.write(data)
            await writer.drain()

    sender = asyncio.create_task(send())
    try:
        while data := await reader.read(65536):
            q.put_nowait((loop.time() + delay, data))
    finally:
        q.put_nowait((loop.time() + delay, b""))
        await sender


async def main(lh: str, lp: int, th: str, tp: int, delay_ms: float) -> None:
    delay = delay_ms / 1000.0

    async def handle(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        tr, tw = await asyncio.open_connection(th, tp)
        await asyncio.gather(pump(r, tw, delay), pump(tr, w, delay), return_exceptions=True)

    server = await asyncio.start_server(handle, lh, lp)
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    print("READY", flush=True)
    async with server:
        await stop.wait()


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4]), float(sys.argv[5])))
