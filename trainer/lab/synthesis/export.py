"""The synthesised graph as files the engine loads: safetensors weights and a ``graph.toml``.

Specialists are ``torch`` units (``grid_unit`` factory, one safetensors file each) with
``k_min = k_max = H``; the router is the root, a ``rule`` unit whose factory
``router_rule`` loads its network (``weights``, relative to ``graph.toml`` like every unit's
file, so a run directory can be moved) and delegates to the specialist it samples.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.lab.synthesis.graph_nets import grid_unit
from trainer.library.graph.decision import Context, Decision
from trainer.library.routing.hard import ROUTER, specialist_names
from trainer.library.routing.nets import GridActorCritic


def save_net(net: GridActorCritic, path: Path) -> None:
    """Write a network's state dict as safetensors."""
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(path))


def load_net(path: Path, n_out: int, hidden: int = 64) -> GridActorCritic:
    """A GridActorCritic with the weights of ``path``."""
    from safetensors.torch import load_file

    net = GridActorCritic(n_out, hidden)
    net.load_state_dict(load_file(str(path)))
    return net


def router_rule(weights: str, k: int, hidden: int = 64, deterministic: bool = False,
                seed: int = 0) -> Callable[[Any, Context], Decision]:
    """Rule-unit factory: delegate to the specialist the router network picks for ``obs``."""
    from safetensors.torch import load_file

    net = grid_unit(k, hidden)
    net.load_state_dict(load_file(weights))
    net.eval()
    names = specialist_names(int(k))
    gen = torch.Generator().manual_seed(int(seed))

    def decide(obs: Any, ctx: Context) -> Decision:
        with torch.no_grad():
            logp = net(torch.as_tensor(np.asarray(obs), dtype=torch.float32).unsqueeze(0))[0][0]
        i = int(torch.argmax(logp)) if deterministic else \
            int(torch.multinomial(logp.exp(), 1, generator=gen)[0])
        return Decision.delegate(names[i])

    return decide


def write_graph(out: Path, env_id: str, k: int, n_actions: int, horizon: int,
                hidden: int = 64, router_hidden: int = 64) -> Path:
    """Write ``graph.toml`` for ``router.safetensors`` and ``expert{i}.safetensors`` in ``out``.

    ``hidden`` is the specialists' width (a monolithic student's is larger), ``router_hidden``
    the router's.
    """
    names = specialist_names(k)
    lines = [
        "# graph.toml written by `pinfactory graph synth`: a router over specialists distilled",
        "# from a teacher's saliency regimes, fine-tuned with PPO.",
        f"#   pinfactory graph run {out / 'graph.toml'} --trace trace.jsonl",
        "", "[graph]", f'root = "{ROUTER}"', "max_depth = 1", "",
        f"[units.{ROUTER}]", 'kind = "rule"', 'entry = "trainer.lab.synthesis.export:router_rule"',
        'weights = "router.safetensors"',
        f"params = {{ k = {k}, hidden = {router_hidden} }}",
        "edges = [" + ", ".join(f'"{n}"' for n in names) + "]", "k_min = 0", "",
    ]
    for n in names:
        lines += [f"[units.{n}]", 'kind = "torch"',
                  'entry = "trainer.lab.synthesis.graph_nets:grid_unit"',
                  f"params = {{ n_out = {n_actions}, hidden = {hidden} }}",
                  f'weights = "{n}.safetensors"', "deterministic = false",
                  f"k_min = {horizon}", f"k_max = {horizon}", ""]
    lines += ["[env]", f'id = "{env_id}"', "image_only = true", ""]
    path = out / "graph.toml"
    path.write_text("\n".join(lines))
    return path


def run_graph(config: Path, episodes: int, seed: int, trace_path: Path) -> tuple[list[float],
                                                                                 list[dict]]:
    """Run the written graph as `pinfactory graph run` does; (returns, trace events)."""
    import gymnasium as gym
    import minigrid  # noqa: F401  (registers the MiniGrid environments)
    from minigrid.wrappers import ImgObsWrapper

    from trainer.library.graph.call_trace import TraceWriter, read_trace
    from trainer.library.graph.deploy import deploy
    from trainer.library.graph.graph_config import load_config

    cfg = load_config(config)
    env = ImgObsWrapper(gym.make(cfg.env["id"]))
    returns = []
    try:
        with TraceWriter(trace_path, keep=False, max_bytes=None) as trace, \
                deploy(cfg, str(config), trace=trace, seed=seed) as dep:
            for ep in range(episodes):
                returns.append(dep.graph.run_episode(env, seed=seed + ep).ret)
    finally:
        env.close()
    return returns, read_trace(trace_path)
