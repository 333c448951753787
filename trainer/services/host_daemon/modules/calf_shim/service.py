"""Shim service: each message waits its sampled delay (or is lost) before it goes on.

Observations (``observation_in`` -> ``observation_out``) cross the preset's uplink, actions
(``action_in`` -> ``action_out``) its downlink, each a ``trainer.library.net.channel.Transmitter``
with its own seeded stream. Pending messages wait in a priority queue by delivery time. Every second
a ``shim`` metrics record counts what was forwarded and lost.
"""

from __future__ import annotations

import heapq
import itertools
import time

import numpy as np

from trainer.library.net import preset
from trainer.library.net.channel import Transmitter

ROUTES = {"observation_in": ("observation_out", "uplink"),
          "action_in": ("action_out", "downlink")}


def run(ctx) -> int:
    edge = preset(ctx.params["preset"])
    seeds = np.random.SeedSequence(int(ctx.params["seed"])).spawn(2)
    links = {"uplink": Transmitter(edge.uplink, seeds[0]),
             "downlink": Transmitter(edge.downlink, seeds[1])}
    pending: list = []
    order = itertools.count()
    forwarded = {"uplink": 0, "downlink": 0}
    t0, last_report = time.monotonic(), time.monotonic()
    ctx.connect()
    while not ctx.stopping.is_set():
        now_ms = (time.monotonic() - t0) * 1e3
        while pending and pending[0][0] <= now_ms:
            _, _, port, direction, data = heapq.heappop(pending)
            ctx.send(port, data)
            forwarded[direction] += 1
        wait = (pending[0][0] - now_ms) / 1e3 if pending else 0.05
        msg = ctx.recv(max(0.0005, min(wait, 0.05)))
        if msg is not None and msg.port in ROUTES:
            port, direction = ROUTES[msg.port]
            arrival = links[direction].send((time.monotonic() - t0) * 1e3)
            if arrival is not None:
                heapq.heappush(pending, (arrival, next(order), port, direction, msg.data))
        if time.monotonic() - last_report >= 1.0:
            last_report = time.monotonic()
            ctx.metric({"type": "shim", "preset": ctx.params["preset"],
                        **{f"{d}_forwarded": n for d, n in forwarded.items()},
                        **{f"{d}_lost": t.lost for d, t in links.items()},
                        "pending": len(pending)})
    return 0
