"""The whole split policy on one machine: a policy server process, an emulated device (capture,
GL encoder, bridge client, HID gadget) and an emulated host, wired by real sockets and FIFOs.
"""

from __future__ import annotations

import asyncio
import functools
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge import KeyStore, connect_tcp, generate_key
from device.capture import DisplayMode, EmulatedDisplayPort
from device.hid.descriptors import KEYBOARD
from device.hid.gadget import HidGadgetWriter, open_node
from device.runtime import DeviceRuntime, Fallback
from trainer.library.serve.launcher import ServerProcess, serve_command

DEVICE_ID = "demo-device"


def start_policy_server(run_dir: Path, mode: str, keys_file: Path | None = None,
                        extra: list[str] | None = None, timeout_s: float = 60.0,
                        wrap: Callable[[list[str]], list[str]] | None = None) -> ServerProcess:
    """`pinfactory serve` for `run_dir` in its own process, not yet started (use `with`).

    `wrap` rewrites the command line, for example to run it inside a network namespace.
    """
    cmd = serve_command("heads", run_dir, "--mode", mode, "--port", "0", *(extra or []))
    if keys_file:
        cmd += ["--keys", str(keys_file)]
    if wrap is not None:
        cmd = wrap(cmd)
    return ServerProcess(cmd, timeout_s=timeout_s, name=f"policy server ({mode})")


@contextmanager
def policy_server(run_dir: Path, mode: str, keys_file: Path | None = None,
                  extra: list[str] | None = None, timeout_s: float = 60.0,
                  wrap: Callable[[list[str]], list[str]] | None = None) -> Iterator[int]:
    """`start_policy_server`, ready: yields its TCP port and stops it on exit."""
    with start_policy_server(run_dir, mode, keys_file, extra, timeout_s, wrap) as server:
        yield server.port


@dataclass
class LoopResult:
    mode: str
    decisions: int
    episodes: int
    mean_return: float
    latency_ms_p50: float
    latency_ms_p95: float
    bytes_per_decision: float
    timeouts: int
    stats: dict[str, Any]
    returns: list[float] = field(default_factory=list)  # every finished episode's, in order


def run_emulated_device(port: int, key: bytes, mode: str, bundle: Path | None,
                        decisions: int, seed: int = 0, deadline_s: float = 0.1,
                        display: DisplayMode | None = None,
                        window_at: tuple[int, int] = (64, 48),
                        connect: Callable[[], Any] | None = None,
                        episodes: int | None = None, task: str = "cartpole") -> LoopResult:
    """Play a pixel task (CartPole unless ``task`` names another of
    `trainer.hosts.emulation.host_kinds.HOST_KINDS`) through capture -> encoder -> bridge ->
    HID gadget -> host.

    ``connect`` opens the bridge connection (default: TCP to ``port`` with ``key``). With
    ``episodes``, the host's episode ``i`` starts on seed ``seed + i`` and the run ends when
    that many are over (or after ``decisions``)."""
    from trainer.hosts.emulation.host_kinds import host_kind

    kind = host_kind(task, "run_emulated_device")
    from device.executors import open_bundle_executor
    from device.run_command import bundle_claim
    from shaders.bundle import Bundle

    with tempfile.TemporaryDirectory() as tmp:
        host = kind.host(Path(tmp) / "hidg0", seed, reseed=episodes is not None)
        source = EmulatedDisplayPort(host.render, display or DisplayMode(1280, 720, 60.0),
                                     window_at=window_at, realtime=False)
        frame_h, frame_w = host.render().shape[:2]
        crop = source.window_crop(frame_h, frame_w)
        writer = HidGadgetWriter(KEYBOARD, open_node(host.fifo))
        mapping = kind.mapping()

        def sink(action: Any) -> None:
            for report in mapping(action):
                writer.send(report)
            host.pump()  # the host polls its HID endpoint

        encoder = open_bundle_executor(bundle, "gl") if mode == "split" else None
        claim = bundle_claim(Bundle.load(bundle)) if mode == "split" else None
        connect = connect or functools.partial(connect_tcp, "127.0.0.1", port,
                                               device_id=DEVICE_ID, key=key, bundle=claim)
        runtime = DeviceRuntime(source, encoder, sink, connect, deadline_s=deadline_s,
                                fallback=Fallback("hold"), crop=crop)

        async def main() -> None:
            await runtime.connect_first()
            await runtime.run(decisions, until=None if episodes is None else
                              lambda: len(host.returns) >= episodes)
            await runtime.close()

        try:
            asyncio.run(main())
        finally:
            if encoder is not None:
                encoder.close()
            host.close()
        s = runtime.stats.summary()
        returns = host.returns or [float("nan")]
        return LoopResult(mode, s["decisions"], len(host.returns),
                          float(sum(returns) / len(returns)), s["latency_ms_p50"],
                          s["latency_ms_p95"], s["bytes_per_decision"], s["timeouts"], s,
                          list(host.returns))


def write_keys(directory: Path) -> tuple[Path, bytes]:
    """A key store with one device key, as an operator provisions it."""
    key = generate_key()
    path = directory / "keys.json"
    KeyStore({DEVICE_ID: key}).save(path)  # 0600 from its creation
    return path, key
