"""The one list of CALF deployment modes (thesis section 8.4.5), importing nothing.

``SIM_MODES`` run in virtual time and ``RT_MODES`` in real time over the bridge, each with
the link (a ``trainer.library.net`` preset or regime name) it runs behind; ``MODES`` is both, in
table order, and ``MODE_LABELS`` their column headings. ``trainer.lab.calf.evaluate`` runs them;
the command line lists them from here without loading the experiments.
"""

SIM_MODES: dict[str, str] = {"sim-clean": "baseline", "sim-net": "wifi-normal",
                             "sim-degraded": "wifi-degraded"}
RT_MODES: dict[str, str] = {"rt-ethernet": "ethernet-clean", "rt-wifi-normal": "wifi-normal",
                            "rt-wifi-degraded": "wifi-degraded"}
MODES: tuple[str, ...] = (*SIM_MODES, *RT_MODES)
MODE_LABELS: dict[str, str] = dict(zip(MODES, (
    "Sim-Clean", "Sim+Net", "Sim+Net-D", "Real-Eth", "Wi-Fi-N", "Wi-Fi-D"), strict=True))
