"""One progress style for every long trainer command: the rich bar that SB3 draws for
``learn(progress_bar=True)`` (tqdm's rich front end), so `train`, its distillation, `calf
train` and `craft validate` look alike.

tqdm's rich bar shows its description but not tqdm's postfix, so what a bar reports beside
its count (a loss, a return) goes into the description: `ProgressBar.note`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

LOG_WIDTH = 120  # columns of a bar written to a file or a pipe


def _columns(unit: str) -> tuple[Any, ...]:
    """tqdm's rich columns, with a rate that reads "13.2 s/round" when a unit takes longer
    than a second (tqdm's would say "0 round/s")."""
    from rich.progress import (
        BarColumn,
        ProgressColumn,
        Text,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from tqdm.rich import FractionColumn

    class Rate(ProgressColumn):
        def render(self, task: Any) -> Any:
            speed = task.speed
            if not speed:
                return Text(f"? {unit}/s", style="progress.data.speed")
            text = f"{speed:,.0f} {unit}/s" if speed >= 1 else f"{1 / speed:,.1f} s/{unit}"
            return Text(text, style="progress.data.speed")

    return ("[progress.description]{task.description}"
            "[progress.percentage]{task.percentage:>4.0f}%", BarColumn(bar_width=None),
            FractionColumn(), "[", TimeElapsedColumn(), "<", TimeRemainingColumn(), ",", Rate(),
            "]")


class ProgressBar:
    """A rich progress bar over ``total`` ``unit``s titled ``title``; a no-op when not
    ``enabled``. A context manager; ``close`` prints the final state."""

    def __init__(self, total: float, title: str, unit: str = "step", *, enabled: bool = True,
                 leave: bool = True) -> None:
        from rich.console import Console
        from tqdm import TqdmExperimentalWarning
        from tqdm.rich import tqdm

        self.title = title
        options: dict[str, Any] = {}
        if enabled and not Console().is_terminal:
            # a log or a pipe: the final state on one line, not cut to rich's default 80 columns
            options["console"] = Console(width=LOG_WIDTH)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TqdmExperimentalWarning)
            self._bar = tqdm(total=total, desc=title, unit=unit, disable=not enabled,
                             leave=leave, options=options, progress=_columns(unit))

    @property
    def n(self) -> float:
        return self._bar.n

    def update_to(self, done: float) -> None:
        """Move the bar to ``done`` (never past its total, never back)."""
        target = min(done, self._bar.total) if self._bar.total is not None else done
        if target > self._bar.n:
            self._bar.update(target - self._bar.n)

    def update(self, by: float = 1) -> None:
        self.update_to(self._bar.n + by)

    def note(self, **values: Any) -> None:
        """Show ``values`` after the title: ``note(loss="0.12", student=500)``."""
        parts = [self.title, *(f"{k} {v}" for k, v in values.items())]
        self._bar.set_description_str(" · ".join(parts))

    def close(self) -> None:
        self._bar.close()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()




def training_progress(total: int, title: str, *, every_s: float = 1.0,
                      on_end: Callable[[Any], None] | None = None) -> Any:
    """An SB3 callback drawing a `ProgressBar` over the ``total`` steps of one ``learn()``
    call, never past it (PPO overshoots to a whole rollout), with the recent mean episode
    return in its title once a second; ``on_end(callback)`` runs after the bar's last line."""
    import time

    from stable_baselines3.common.callbacks import BaseCallback

    class TrainingProgress(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self._next = 0.0
            self._start = 0
            self.bar: ProgressBar | None = None

        def _on_training_start(self) -> None:
            self._start = self.model.num_timesteps
            self.bar = ProgressBar(total, title)

        def _on_step(self) -> bool:
            assert self.bar is not None
            done = self.num_timesteps - self._start
            now = time.monotonic()
            if now >= self._next or done >= total:
                self._next = now + every_s
                buf = self.model.ep_info_buffer
                if buf:
                    self.bar.note(**{"return": f"{sum(e['r'] for e in buf) / len(buf):.1f}"})
            self.bar.update_to(done)
            return True

        def _on_training_end(self) -> None:
            if self.bar is not None:
                self.bar.close()
            if on_end is not None:
                on_end(self)

    return TrainingProgress()


__all__ = ["ProgressBar", "training_progress"]
