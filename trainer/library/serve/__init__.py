"""The policy server: one server for every kind of handler, and one way to launch it.

- ``handler``: the ``Handler`` interface (per-session ``open``/``close``, ``handle(session,
  data)``) and ``BatchHandler`` (``prepare`` each packet, ``run_batch`` many at once).
- ``policy_server``: ``PolicyServer``, which owns sessions, batching, JSON-lines metrics,
  rejections and listening (TCP, UDP, Unix; device keys; TLS) for any handler.
- ``batcher``: ``DynamicBatcher``; a lone request is dispatched at once, batches form only
  when several devices are sending, ``max_delay_s`` bounds how long a forming batch waits.
- ``heads``: ``PolicyHead`` and ``HeadHandler``, a trained policy head in split or
  server-only mode. The CALF ticked service (``trainer.lab.calf.realtime.TickedPolicy``) and the
  remote graph units (``trainer.library.graph.remote.UnitHandler``) are handlers defined beside
  their experiments.
- ``process``: the body of a server process (listen, say ready, serve until stopped).
- ``launcher``: ``ServerProcess`` starts a server process and waits for its one ready signal,
  a JSON line ``{"event": "ready", "transport": ..., "host": ..., "port": ...}`` on stdout.

The entry point is ``pinfactory serve TARGET --handler heads|calf|graph``
(``trainer.commands.serve``).
"""

HEAD_MODES = ("split", "server-only")
"""What devices send a served policy head: feature maps, or raw frames (the baseline)."""
