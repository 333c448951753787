"""Saliency-guided graph synthesis (thesis section 5.6): from one teacher to a policy graph.

Stages, one module each: ``teacher`` (SB3 PPO on the 7x7x3 view; or ``dagger``, the same
policy imitating ``expert``, a planner that reads the full grid), ``rollouts``, ``saliency``
(action-conditioned gradient saliency), ``regimes`` (PCA, K-means with silhouette selection,
temporal smoothing; HMM and random baselines), ``masking`` (validation), ``unit_pretraining``
(specialists by KL, router by cross-entropy), ``finetune`` (PPO through the graph engine),
``export`` (safetensors + ``graph.toml``), ``plots``; ``baselines`` names the conditions and
``pipeline`` runs the stages in a resumable run directory (``pinfactory graph synth``).

The package imports nothing heavy itself (the CLI lists ``CONDITIONS`` when it builds its
parser); import ``trainer.lab.synthesis.pipeline`` for ``SynthConfig`` and ``synthesise``.
"""

from trainer.lab.synthesis.baselines import CONDITIONS, Condition

__all__ = ["CONDITIONS", "Condition"]
