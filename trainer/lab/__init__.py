"""The lab layer: the thesis experiments, built on the library and the hosts.

``calf`` (network-aware training and evaluation), ``synthesis`` (saliency-guided
graph synthesis), ``distillation`` (privileged teachers and critics),
``web_students`` (MiniConv students of the web host's DOM teacher). Imports the
library and hosts layers, never services or commands (docs/design.md).
"""
