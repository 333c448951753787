"""The one list of link preset names and of training regime names, importing nothing.

``trainer.library.net.presets`` defines what each name means; the command line lists the names from
here, so ``pinfactory --help`` does not load the models.
"""

PRESETS: tuple[str, ...] = ("ethernet-clean", "wifi-normal", "wifi-degraded")
REGIMES: tuple[str, ...] = ("baseline", "delay-only", "full", "latency-only", "stochastic",
                            "loss-only")
