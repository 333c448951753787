"""CALF: the experiments that put network links between environments and policies.

The links themselves (delay, loss, bandwidth and reordering toxics, presets and regimes,
traces, the tracer, the wall-clock forwarder, namespace shaping) are the link library,
``trainer.library.net``. Here:

- ``virtual_clock``: ``NetworkDelay``, a Gymnasium wrapper running an ``EdgeModel`` in
  simulated time (with the action schedule and plans), and ``virtual_clock``, which stacks it
  with the augmentations.
- ``augment``: the augmentation wrappers, one concern each (``FrameStack``,
  ``ActionHistory``, ``ScheduledActions``, ``ObservationAge``), and ``Augmenter``, the same
  vector built on the policy side.
- ``modes``: the one list of deployment modes and their labels.
- ``calf_envs``, ``calf_training``: the experiments' environments and network-aware training regimes
  (``CalfTrainConfig``, ``train_calf``, ``load_run_config``); ``plan_ppo``: PPO crediting the
  plan entries that acted.
- ``policy``, ``realtime``, ``inbox``, ``rt_client``: a trained policy served over the
  bridge, once a control period, and the real-time environment loop behind a wall-clock shim.
- ``evaluate``, ``report``: deployment modes, per-seed statistics, tables and plots.

Importing the package loads nothing; import the module you need.
"""
