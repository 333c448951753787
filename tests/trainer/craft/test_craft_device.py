"""A generated Tetris variant as the device's host, end to end: the emulated display captures
its render, the device runtime sends each frame to a policy server over the bridge, the
server's MultiDiscrete answer goes out through the chord mapping and the HID gadget FIFO,
and the chord host steps the variant once per keyboard report it reads."""

from __future__ import annotations

import asyncio
import functools
import zlib

import numpy as np
import pytest

from bridge import connect_tcp, serve_tcp
from device.actuate import HidActionSink
from device.capture import DisplayMode, EmulatedDisplayPort
from device.hid.descriptors import KEYBOARD
from device.hid.gadget import HidGadgetWriter, open_node
from device.hid.mapping import KEY_A, KEY_B, KEY_DOWN, KEY_LEFT, KEY_UP, KeyChordMapping
from device.runtime import DeviceRuntime, Fallback
from trainer.hosts.emulation.chord_host import ChordHost, chord_action
from trainer.lab.craft.candidates import read_candidate, write_family_candidates
from trainer.lab.craft.families import FAMILIES

DECISIONS = 80


class FramePolicy:
    """A MultiDiscrete policy on pixels: its action is drawn from a generator seeded by the
    frame's bytes, so the same screen always gets the same answer. Keeps what it saw."""

    def __init__(self) -> None:
        self.frames: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []

    def __call__(self, session, data) -> np.ndarray:
        frame = np.asarray(data.body.data)
        rng = np.random.default_rng(zlib.crc32(frame.tobytes()))
        a = rng.integers([5, 2, 2]).astype(np.int64)
        self.frames.append(frame.copy())
        self.actions.append(a)
        return a


def test_the_device_plays_a_generated_tetris_variant_through_the_chord_keyboard(tmp_path):
    folder = write_family_candidates("tetris", 1, tmp_path / "candidates", seed=3)[0]
    candidate = read_candidate(folder)
    env = FAMILIES["tetris"].make_env(candidate.params)
    host = ChordHost(env, tmp_path / "hidg0", seed=candidate.seed)
    source = EmulatedDisplayPort(host.render, DisplayMode(640, 480, 60.0), window_at=(40, 30),
                                 realtime=False)
    crop = source.window_crop(84, 84)
    sink = HidActionSink(KeyChordMapping(), HidGadgetWriter(KEYBOARD, open_node(host.fifo)))
    policy = FramePolicy()
    screens: list[np.ndarray] = []  # the host's screen at each decision
    device_actions: list[np.ndarray] = []

    def decided(record: dict) -> None:
        device_actions.append(np.asarray(record["action"]))
        host.pump()  # the host polls its HID endpoint after each report

    async def main() -> None:
        server = await serve_tcp("127.0.0.1", 0, policy, keys=None)
        connect = functools.partial(connect_tcp, "127.0.0.1", server.port, device_id="pi",
                                    key=None)
        runtime = DeviceRuntime(source, None, sink, connect, deadline_s=5.0,
                                fallback=Fallback("hold"), crop=crop, on_decision=decided)
        await runtime.connect_first()
        for _ in range(DECISIONS):
            screens.append(host.render())
            await runtime.step()
        await runtime.close()
        server.close()
        return runtime.stats

    try:
        stats = asyncio.run(main())
        host.pump()  # the release the device sent on closing
    finally:
        host.close()
    assert stats.decisions == stats.actions == DECISIONS and stats.timeouts == 0
    # the server saw the variant's screen, exactly as rendered
    assert len(policy.frames) == DECISIONS
    for seen, screen in zip(policy.frames, screens, strict=True):
        assert np.array_equal(seen[..., :3], screen)
    # every action the device sent reached the env as that MultiDiscrete action, one step each
    assert [a.tolist() for a in device_actions] == [a.tolist() for a in policy.actions]
    decoded = [a.tolist() for a in host.actions]
    assert decoded[:DECISIONS] == [a.tolist() for a in policy.actions]
    assert decoded[DECISIONS:] == [[0, 0, 0]]  # closing lets every key go: one no-op step
    assert host.steps == DECISIONS + 1
    assert len({tuple(a) for a in decoded}) > 5  # arrows and both buttons were exercised
    # the env the host stepped went where the same actions take a fresh copy of the variant
    twin = FAMILIES["tetris"].make_env(candidate.params)
    obs, _ = twin.reset(seed=candidate.seed)
    ends = 0
    for t, a in enumerate(decoded):
        if t < DECISIONS:
            assert np.array_equal(obs, screens[t])
        obs, _, term, trunc, _ = twin.step(np.array(a))
        if term or trunc:
            ends += 1
            obs, _ = twin.reset()
    assert len(host.returns) == ends


@pytest.mark.parametrize(("keys", "expected"), [
    (frozenset(), [0, 0, 0]),
    (frozenset({KEY_UP}), [1, 0, 0]),
    (frozenset({KEY_DOWN, KEY_A}), [2, 1, 0]),
    (frozenset({KEY_LEFT, KEY_A, KEY_B}), [3, 1, 1]),
    (frozenset({KEY_B, 0x2C}), [0, 0, 1]),  # another key (space) is ignored
])
def test_held_keys_decode_back_to_the_chord_that_holds_them(keys, expected):
    mapping = KeyChordMapping()
    assert chord_action(keys, mapping).tolist() == expected
    if len(keys - {0x2C}) == len(keys):
        (report,) = mapping(np.array(expected))
        assert frozenset(report.keys) == keys


def test_the_chord_host_refuses_an_env_it_cannot_play(tmp_path):
    import gymnasium as gym

    with pytest.raises(ValueError, match=r"the chord host plays MultiDiscrete\(\[5, 2, 2\]\)"):
        ChordHost(gym.make("CartPole-v1"), tmp_path / "hidg0")
