"""The conditions of thesis Tables 5.4-5.5 as options of one pipeline.

A condition names the feature that is clustered, the segmentation method, whether labels are
smoothed, and for the monolithic students the optimiser settings; every other stage is shared.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Condition:
    """How regimes (or a single monolithic unit) are derived."""

    name: str
    feature: str = "saliency"        # saliency | obs | hidden
    method: str = "kmeans"           # kmeans | hmm | random | monolithic
    smoothing: bool = True
    distill_lr: float = 1e-3
    finetune_lr: float = 3e-4
    doc: str = ""


CONDITIONS = {c.name: c for c in (
    Condition("saliency", doc="K-means on saliency maps, smoothed (the thesis's method)"),
    Condition("random", method="random", doc="uniform random labels at K, smoothed"),
    Condition("raw", feature="obs", doc="K-means on raw observations"),
    Condition("hidden", feature="hidden", doc="K-means on the teacher's 64-unit hidden state"),
    Condition("no-smoothing", smoothing=False, doc="saliency K-means labels used unsmoothed"),
    Condition("hmm", feature="obs", method="hmm",
              doc="Gaussian HMM on PCA-embedded observation sequences (K = 2 unless given)"),
    Condition("mono-std", method="monolithic",
              doc="one parameter-matched student, distillation lr 1e-3, PPO lr 3e-4"),
    Condition("mono-teacher", method="monolithic", distill_lr=2.5e-4, finetune_lr=2.5e-4,
              doc="one parameter-matched student with the teacher's PPO learning rate"),
)}


def condition(name: str) -> Condition:
    """The condition called ``name``; ValueError listing the known ones."""
    if name not in CONDITIONS:
        raise ValueError(f"condition={name!r} is not one of {', '.join(CONDITIONS)}")
    return CONDITIONS[name]


# What each specialist is distilled on (`pinfactory graph synth --specialist-data`): its
# regime's frames, or the frames the pretrained router's H-step calls give it.
SPECIALIST_DATA = ("regimes", "calls")
