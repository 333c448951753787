"""A ready-made policy graph for CartPole, written by ``pinfactory graph example``.

Its units are rules, so it needs no trained model: a manager (``rules.cartpole_manager``)
delegates to ``stabiliser`` while the pole leans more than 1 degree and to ``recenter``
otherwise. ``recenter`` is placed on the desktop, so ``graph run --mode split`` asks it over
the emulated Wi-Fi link, with ``stabiliser`` as its local fallback when an answer is late.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from trainer.library.graph.decision import Context

GRAPH_TOML = """\
# graph.toml: a CartPole policy graph of rule units (no trained model needed).
#   pinfactory graph run graph.toml                        # every unit in this process
#   pinfactory graph run graph.toml --mode split --trace trace.jsonl
# In split mode the desktop units run in a server process behind the emulated [network] link.

[graph]
root = "manager"
max_depth = 1                  # calls below the root

# Delegates to `stabiliser` while |pole angle| > angle_deg, otherwise to `recenter`.
[units.manager]
kind = "rule"
entry = "trainer.library.graph.rules:cartpole_manager"
params = { angle_deg = 1.0 }
edges = ["stabiliser", "recenter"]

# Pushes the cart toward the side the pole falls; its termination returns to the manager
# once the pole is within 5 degrees (below that, after one action).
[units.stabiliser]
kind = "rule"
entry = "trainer.library.graph.example:stabilise"
termination = "trainer.library.graph.rules:pole_upright"
k_max = 25                     # at most 25 actions per call

# Keeps the pole up while bringing the cart back to the middle; its termination returns
# once the pole leans past 5 degrees.
[units.recenter]
kind = "rule"
entry = "trainer.library.graph.example:recenter"
termination = "trainer.library.graph.rules:pole_tilted"
k_max = 25
placement = "desktop"          # split mode: asked over the network
deadline_ms = 100              # an answer later than this ...
fallback = "stabiliser"        # ... and this local unit acts instead

[env]
id = "CartPole-v1"

[network]                      # the emulated link of split runs
preset = "wifi-normal"
seed = 0
"""


def stabilise(obs: Any, ctx: Context) -> int:
    """Push toward the pole's lean, anticipating with its angular velocity."""
    return int(float(obs[2]) + 0.5 * float(obs[3]) > 0)


def recenter(obs: Any, ctx: Context) -> int:
    """Balance with a small pull of the cart toward the middle of the track."""
    x, x_dot, theta, theta_dot = (float(v) for v in obs[:4])
    return int(0.1 * x + 0.5 * x_dot + 5.0 * theta + theta_dot > 0)


def write_example(out_dir: str | Path) -> Path:
    """Write ``graph.toml`` into ``out_dir``; returns its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "graph.toml"
    path.write_text(GRAPH_TOML)
    return path
