"""Throughput of CartPole bare vs through the virtual-clock shim (Wi-Fi-degraded preset).

Measures raw env steps/s (fixed alternating actions, auto-reset) and PPO training steps/s
(CPU, one torch thread), reports medians over repeats, and the latency the wall-clock
forwarder adds with no impairment (median loopback echo round trip through it minus direct,
TCP and UDP; one event loop runs echo server, shim and client). Writes
``bench/results/calf_throughput.json``.

    .venv/bin/python bench/calf_throughput.py [--steps 100000] [--repeats 5]
        [--ppo-steps 4096] [--ppo-repeats 3] [--echoes 2000]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym

from trainer.lab.calf.virtual_clock import virtual_clock
from trainer.library.net import EdgeModel, WallClockShim, preset

RESULTS = Path(__file__).resolve().parent / "results" / "calf_throughput.json"
PRESET = "wifi-degraded"


def make_bare() -> gym.Env:
    return gym.make("CartPole-v1")


def make_shimmed() -> gym.Env:
    return virtual_clock(gym.make("CartPole-v1"), preset(PRESET))


def env_steps_per_s(make: Callable[[], gym.Env], steps: int) -> float:
    """Steps/s of a plain loop over ``make()`` with auto-reset."""
    env = make()
    env.reset(seed=0)
    step, reset = env.step, env.reset
    t0 = time.perf_counter()
    for k in range(steps):
        _, _, term, trunc, _ = step(k & 1)
        if term or trunc:
            reset()
    return steps / (time.perf_counter() - t0)


def ppo_steps_per_s(wrapper: type | None, steps: int) -> float:
    """PPO (SB3 defaults except n_steps=512) training steps/s on one env."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)
    kwargs = {"edge": preset(PRESET)} if wrapper else None
    venv = make_vec_env("CartPole-v1", n_envs=1, seed=0, wrapper_class=wrapper,
                        wrapper_kwargs=kwargs)
    model = PPO("MlpPolicy", venv, n_steps=512, batch_size=64, seed=0, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return model.num_timesteps / (time.perf_counter() - t0)


class _UdpEcho(asyncio.DatagramProtocol):
    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.transport.sendto(data, addr)


class _UdpClient(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.got: asyncio.Queue[bytes] = asyncio.Queue()

    def datagram_received(self, data: bytes, addr) -> None:
        self.got.put_nowait(data)


async def _tcp_rtts(addr, n: int) -> list[float]:
    r, w = await asyncio.open_connection(*addr)
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        w.write(b"x" * 32)
        await r.readexactly(32)
        out.append(time.perf_counter() - t0)
    w.close()
    await w.wait_closed()
    return out


async def _udp_rtts(addr, n: int) -> list[float]:
    loop = asyncio.get_running_loop()
    transport, proto = await loop.create_datagram_endpoint(_UdpClient, remote_addr=addr)
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        transport.sendto(b"x" * 32)
        await proto.got.get()
        out.append(time.perf_counter() - t0)
    transport.close()
    return out


async def _wallclock_added_us(n: int) -> dict[str, dict[str, float]]:
    async def echo(reader, writer) -> None:
        while data := await reader.read(65536):
            writer.write(data)
        writer.close()

    loop = asyncio.get_running_loop()
    server = await asyncio.start_server(echo, "127.0.0.1", 0)
    tcp_target = server.sockets[0].getsockname()[:2]
    udp_echo, _ = await loop.create_datagram_endpoint(_UdpEcho, local_addr=("127.0.0.1", 0))
    udp_target = udp_echo.get_extra_info("sockname")[:2]
    out = {}
    for proto, target, rtts in (("tcp", tcp_target, _tcp_rtts), ("udp", udp_target, _udp_rtts)):
        direct = statistics.median(await rtts(target, n))
        async with WallClockShim(target, EdgeModel(), protocol=proto, seed=0) as shim:
            via = statistics.median(await rtts(shim.address, n))
        out[proto] = {"direct_rtt_us": 1e6 * direct, "shim_rtt_us": 1e6 * via,
                      "added_rtt_us": 1e6 * (via - direct),
                      "added_one_way_us": 0.5e6 * (via - direct)}
    server.close()
    udp_echo.close()
    return out


def median_of(fn: Callable[[], float], repeats: int) -> tuple[float, list[float]]:
    runs = [fn() for _ in range(repeats)]
    return statistics.median(runs), runs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=100_000, help="env steps per repeat")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--ppo-steps", type=int, default=4096, help="PPO timesteps per repeat")
    p.add_argument("--ppo-repeats", type=int, default=3)
    p.add_argument("--echoes", type=int, default=2000, help="round trips per wall-clock case")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)

    rows = {}
    for name, make in (("bare", make_bare), ("shim", make_shimmed)):
        rows[f"env_{name}"] = median_of(lambda m=make: env_steps_per_s(m, args.steps), args.repeats)
    if args.ppo_repeats > 0:
        for name, wrapper in (("bare", None), ("shim", virtual_clock)):
            rows[f"ppo_{name}"] = median_of(
                lambda w=wrapper: ppo_steps_per_s(w, args.ppo_steps), args.ppo_repeats
            )

    bare_s, shim_s = rows["env_bare"][0], rows["env_shim"][0]
    result = {
        "preset": PRESET,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "processor": platform.processor() or platform.machine()},
        "env_steps": args.steps,
        "ppo_steps": args.ppo_steps,
        "results": {
            k: {"median_steps_per_s": med, "steps_per_hour": med * 3600, "runs": runs}
            for k, (med, runs) in rows.items()
        },
        "shim_over_bare_env": shim_s / bare_s,
        "shim_overhead_us_per_step": 1e6 * (1 / shim_s - 1 / bare_s),
    }
    if "ppo_bare" in rows:
        result["shim_over_bare_ppo"] = rows["ppo_shim"][0] / rows["ppo_bare"][0]
    if args.echoes > 0:
        result["wallclock_unimpaired"] = asyncio.run(_wallclock_added_us(args.echoes))

    print(f"{'case':<10} {'steps/s (median)':>18} {'steps/hour':>16}")
    for k, (med, _) in rows.items():
        print(f"{k:<10} {med:>18,.0f} {med * 3600:>16,.0f}")
    print(f"shim/bare env steps: {result['shim_over_bare_env']:.3f} "
          f"(overhead {result['shim_overhead_us_per_step']:.1f} us/step)")
    if "shim_over_bare_ppo" in result:
        print(f"shim/bare PPO steps: {result['shim_over_bare_ppo']:.3f}")
    for proto, w in result.get("wallclock_unimpaired", {}).items():
        print(f"wall-clock {proto}: median RTT direct {w['direct_rtt_us']:.0f} us, via shim "
              f"{w['shim_rtt_us']:.0f} us, added {w['added_one_way_us']:.0f} us per direction")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
