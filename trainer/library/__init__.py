"""The library layer: what trains, serves and routes (the lowest layer of trainer/).

MiniConv in torch, extractors, pixel environments, training and run files; the link
library (``net``), the policy server (``serve``), policy graphs (``graph``) and
routers (``routing``). Imports no other layer of trainer/ (docs/design.md).
"""
