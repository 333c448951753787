"""`pinfactory device run` with `[actuator] type = "can"`: the server's actions become CAN frames
on a python-can virtual bus, a bus-off is recovered inside the run loop, and the neutral frame
goes out at the end."""

import json
import threading
import uuid

import can
import numpy as np
import pytest

from device.can_sink import CAN_ERR_BUSOFF
from device.command_line import main
from device.config import load_device_config
from tests.device.run_support import CAN_DRIVE_TABLE, ServerThread, emulated_device_toml

BUS_OFF_AFTER = 10  # frames the peer sees before it reports bus-off
DECISIONS = 60


def _config(tmp_path, port, channel):
    actuator = '[actuator]\ntype = "can"\n' + CAN_DRIVE_TABLE.format(channel=channel)
    return emulated_device_toml(tmp_path, port, actuator, mode="32x24@200")


class Peer:
    """The other node on the bus: records frames and, after BUS_OFF_AFTER of them, sends the
    error frame a controller raises on bus-off."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.before: list[bytes] = []
        self.after: list[bytes] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None or msg.is_error_frame:
                continue
            (self.after if len(self.before) >= BUS_OFF_AFTER else self.before).append(
                bytes(msg.data))
            if len(self.before) == BUS_OFF_AFTER and not self.after:
                self.before.append(b"")  # marks the bus-off point once
                self.bus.send(can.Message(is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF,
                                          data=bytes(8)))

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.bus.shutdown()


def test_can_actions_through_device_run_survive_bus_off(tmp_path, capsys):
    channel = f"pf-run-{uuid.uuid4().hex}"
    server = ServerThread(lambda seq: np.array([0.25], np.float32))
    peer = Peer(channel)
    try:
        config = _config(tmp_path, server.port, channel)
        assert main(["device", "run", "--config", str(config),
                     "--decisions", str(DECISIONS)]) == 0
    finally:
        server.stop()
        peer.stop()
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    sink = summary["sink"]
    assert summary["decisions"] == DECISIONS and summary["actions"] == DECISIONS
    assert sink["bus_off_events"] == 1 and sink["recoveries"] == 1
    # every action is a frame sent or one counted as not sent while the bus was off
    assert sink["sent"] + sink["not_sent_bus_off"] + sink["errors"] == DECISIONS
    throttle = (25).to_bytes(2, "little", signed=True)
    assert peer.before[:BUS_OFF_AFTER] == [throttle] * BUS_OFF_AFTER
    assert peer.after[:-1] and set(peer.after[:-2]) == {throttle}  # back to serving
    assert peer.after[-1] == bytes(2)  # the neutral command last
    assert len(peer.before) - 1 + len(peer.after) == sink["sent"] + sink["safe_sent"] + 1


def test_type_can_without_a_can_table_is_one_line(tmp_path):
    path = tmp_path / "d.toml"
    path.write_text('[actuator]\ntype = "can"\n')
    with pytest.raises(ValueError, match=r"d\.toml: \[actuator\] type = 'can' needs a \[can\] "
                                         r"table \(bus and frames\)$"):
        load_device_config(path)
