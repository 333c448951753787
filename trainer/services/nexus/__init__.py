"""CALF NEXUS: the hub (nats-server) that devices and policy servers meet on (docs/nexus.md)."""
