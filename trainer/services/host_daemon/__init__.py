"""HOST: one machine's services from module packages (thesis section 8.3, layer 2).

- ``module_packages``: the module package format (``info.json``) and the module library;
- ``local_routing``: local routing between services' outputs and inputs over Unix sockets;
- ``service_context``: what runs inside one service process (``ServiceContext``);
- ``supervisor``: one process per service, restart on failure with bounded backoff, logs;
- ``wiring``: a graph wired from modules -> a graph config and the services to start;
- ``daemon``: the host daemon (state dir, control socket, router, supervisor, console);
- ``control``: the client side of the control socket (``pinfactory host status|stop``).

The format, protocol and commands are documented in docs/host.md.
"""
