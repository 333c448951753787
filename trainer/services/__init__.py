"""The services layer: long-running daemons on top of the library.

``host_daemon`` (HOST: services from module packages, local routing), ``console``
(its web console), ``nexus`` (the NATS hub). Imports the library, hosts and lab
layers, never commands (docs/design.md).
"""
