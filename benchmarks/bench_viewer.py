"""The live viewer's memory under a client that stops reading (services/viewer/service.py BACKLOG).

    python -m benchmarks.bench_viewer      # prints a Markdown section

A Foxglove WebSocket client subscribes to a camera's colour topic, then stops reading its socket; the viewer's
server logs IMAGES 640x480 colour images (0.9 MB each) to it. Each setting runs in a process of its own, and
its resident memory's growth is measured: the shipped backlog against the SDK's own default (the baseline,
measured in the same run).
"""
from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
import time

IMAGES = 600


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096 / 1e6


def grow(backlog: int | None) -> float:
    """MB the viewer's process grows by while IMAGES images are sent to a stalled client."""
    import numpy as np
    import websockets

    import services.viewer.service as viewer
    from services.viewer.bridge import raw_image
    viewer.BACKLOG = backlog
    live = viewer.FoxgloveLive("127.0.0.1", 0, "bench", {"/view/camera/cam0/color": "RawImage"})
    subscribed = threading.Event()

    async def stalled() -> None:
        ws = await websockets.connect(f"ws://127.0.0.1:{live.port}", subprotocols=[viewer.SDK_SUBPROTOCOL],
                                      max_size=None)
        channel = None
        while channel is None:
            said = json.loads(await ws.recv())
            if said.get("op") == "advertise":
                channel = next(c["id"] for c in said["channels"] if c["topic"] == "/view/camera/cam0/color")
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channel}]}))
        ws.transport.pause_reading()   # it reads no more: the socket's buffers fill, then the server's queue
        subscribed.set()
        await asyncio.sleep(3600)
    threading.Thread(target=lambda: asyncio.run(stalled()), daemon=True).start()
    subscribed.wait(30)
    time.sleep(1.0)
    image = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    before = rss_mb()
    for i in range(IMAGES):
        live.log("/view/camera/cam0/color", raw_image(image, "rgb8", i, "cam0"), i)
        time.sleep(0.005)
    time.sleep(3.0)
    return rss_mb() - before


def measured(backlog: str) -> float:
    out = subprocess.run([sys.executable, "-m", "benchmarks.bench_viewer", "--one", backlog], capture_output=True,
                         text=True, timeout=300, check=True).stdout
    return float(out.strip().splitlines()[-1])


def main() -> None:
    if sys.argv[1:2] == ["--one"]:
        print(grow(None if sys.argv[2] == "default" else int(sys.argv[2])))
        return
    from services.viewer.service import BACKLOG
    default, shipped = measured("default"), measured(str(BACKLOG))
    print("\n".join([
        "## The viewer under a client that stops reading (`services/viewer/service.py`)", "",
        f"{IMAGES} colour images of 0.9 MB logged to a Foxglove client that subscribed and then stopped reading; "
        "the growth of the viewer process's resident memory, each setting in a process of its own.", "",
        "| per-client backlog | memory growth | against the SDK's default |", "|---|---|---|",
        f"| the SDK's default (baseline) | {default:.0f} MB | x1.00 |",
        f"| {BACKLOG} messages (shipped) | {shipped:.0f} MB | x{shipped / default:.2f} |", ""]))


if __name__ == "__main__":
    main()
