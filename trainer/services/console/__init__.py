"""The HOST web console: live devices, policy servers, CALF links, call traces, training
curves, and a page to wire module units into a graph and deploy it (docs/host.md).

``app.create_app(daemon)`` is the Starlette app the host daemon serves; ``metrics_reader`` reads the
JSON-lines metrics the parts write. The page is plain HTML and JavaScript in ``static/``.
"""
