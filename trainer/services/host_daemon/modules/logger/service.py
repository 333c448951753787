"""Logger service: every routed message as one JSON line; a count a second as metrics."""

from __future__ import annotations

import json
import time


def run(ctx) -> int:
    count, last = 0, time.monotonic()
    ctx.connect()
    with open(ctx.work_dir / "messages.jsonl", "a", encoding="utf-8") as out:
        while not ctx.stopping.is_set():
            msg = ctx.recv(0.2)
            if msg is not None:
                out.write(json.dumps({"from": msg.source, "port": msg.port, "t_ns": msg.t_ns,
                                      "data": msg.data}) + "\n")
                count += 1
            if time.monotonic() - last >= 1.0:
                last = time.monotonic()
                out.flush()
                ctx.metric({"type": "logger", "messages": count})
    return 0
