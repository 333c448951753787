"""Environment service: steps a Gymnasium env on the actions routed to it.

Each observation goes out on ``observation`` with a sequence number and the send time; the
answer on ``action`` echoes them with the agent's receive and reply times, which feed a
``LatencyTracer`` (the bridge's timestamps). Every second the service writes a ``link``
metrics record (uplink/downlink delay, round trip, loss) and one ``episode`` record per
episode. An answer later than ``action_timeout_ms`` holds the last action (counted);
``period_ms`` paces the steps (20: CartPole's 50 Hz; 0: as fast as answers come).
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

from bridge import Action, Data
from trainer.library.net.tracer import LatencyTracer


def _link_record(tracer: LatencyTracer, name: str) -> dict:
    up = tracer.uplink_records()
    delivered = [r.latency_ms for r in up if not r.lost]
    down = [r.latency_ms for r in tracer.downlink_records()]
    rtt = tracer.round_trips_ms()

    def p(values, q):
        return round(float(np.percentile(values, q)), 3) if len(values) else None

    return {"type": "link", "link": name, "packets": len(up),
            "loss": round(1 - len(delivered) / len(up), 4) if up else None,
            "uplink_ms_p50": p(delivered, 50), "uplink_ms_p95": p(delivered, 95),
            "downlink_ms_p50": p(down, 50), "downlink_ms_p95": p(down, 95),
            "rtt_ms_p50": p(rtt, 50), "rtt_ms_p95": p(rtt, 95)}


def run(ctx) -> int:
    p = ctx.params
    env = gym.make(p["env_id"])
    timeout_s = float(p["action_timeout_ms"]) / 1e3
    period_s = float(p["period_ms"]) / 1e3
    tracer, window_t = LatencyTracer(), time.monotonic()
    seq, episode, timeouts = 0, 0, 0
    ctx.connect()
    try:
        while not ctx.stopping.is_set() and (not p["episodes"] or episode < p["episodes"]):
            obs, _ = env.reset(seed=int(p["seed"]) + episode)
            ret, step, done, reward, last = 0.0, 0, False, 0.0, 0
            while not ctx.stopping.is_set():
                seq += 1
                t_send = time.monotonic_ns()
                if not done:  # the last observation of an episode gets no answer
                    tracer.data_sent(Data(0, seq, None, t_send))  # type: ignore[arg-type]
                ctx.send("observation", {"obs": np.asarray(obs).tolist(), "reward": reward,
                                         "done": done, "episode": episode, "step": step,
                                         "seq": seq, "t_send_ns": t_send})
                if done:
                    break
                action = _await_action(ctx, seq, timeout_s, tracer)
                if action is None:
                    timeouts += 1
                    action = last
                last = action
                obs, reward, term, trunc, _ = env.step(action)
                ret += float(reward)
                step += 1
                done = bool(term or trunc)
                if time.monotonic() - window_t >= 1.0:
                    ctx.metric({**_link_record(tracer, f"{ctx.name} <-> agent"),
                                "timeouts": timeouts})
                    tracer, window_t = LatencyTracer(), time.monotonic()
                if period_s:
                    time.sleep(period_s)
            ctx.metric({"type": "episode", "episode": episode, "return": ret, "steps": step})
            episode += 1
    finally:
        env.close()
    return 0


def _await_action(ctx, seq: int, timeout_s: float, tracer: LatencyTracer):
    end = time.monotonic() + timeout_s
    while (left := end - time.monotonic()) > 0 and not ctx.stopping.is_set():
        msg = ctx.recv(min(left, 0.2))
        if msg is None or msg.port != "action":
            continue
        a = msg.data
        if a.get("seq") == seq:
            tracer.action_received(Action(0, seq, a["action"], a["t_send_ns"], a["t_recv_ns"],
                                          a["t_reply_ns"]), time.monotonic_ns())
            return a["action"]
    return None
