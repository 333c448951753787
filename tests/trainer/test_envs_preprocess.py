"""Training pixels with the area filter and task crops: equal to render() then numpy, and the
thin pole and the track line kept where point sampling loses or aliases them."""

import gymnasium as gym
import numpy as np
import pytest

from shaders.preprocess import Preprocess, area_bounds, preprocess_frame
from trainer.library.pixel_envs import TASK_CROPS, PixelObservation, make_pixel_env, task_preprocess

SETTINGS = [task_preprocess("cartpole", "area"), task_preprocess("cartpole", "area", crop=True),
            task_preprocess("cartpole", "nearest", crop=True)]


def reference(env: gym.Env, pre: Preprocess) -> np.ndarray:
    frame = np.asarray(env.unwrapped.render())
    return preprocess_frame(frame, 84, 84, pre.window(*frame.shape[:2]), pre.filter)[..., :3]


@pytest.mark.parametrize("pre", SETTINGS, ids=lambda p: f"{p.filter}-crop{p.crop is not None}")
def test_direct_frames_equal_render_then_numpy(pre):
    env = PixelObservation(gym.make("CartPole-v1", render_mode="rgb_array"), preprocess=pre)
    assert env.frames is not None
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(1)
    for step in range(120):
        np.testing.assert_array_equal(obs, reference(env, pre), err_msg=f"step {step}")
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(2)))
        if terminated or truncated:
            obs, _ = env.reset(seed=step)
    for state in [(-2.4, 0.0, -0.21, 0.0), (2.4, 0.0, 0.21, 0.0), (-1.1, 0.0, 3.0, 0.0)]:
        env.unwrapped.state = np.array(state)
        np.testing.assert_array_equal(env.observation(None), reference(env, pre))


def test_general_path_and_pendulum_take_the_filter():
    pre = task_preprocess("cartpole", "area", crop=True)
    fast = make_pixel_env("cartpole", preprocess=pre)
    general = make_pixel_env("cartpole", direct_render=False, preprocess=pre)
    a, b = fast.reset(seed=2)[0], general.reset(seed=2)[0]
    for action in [1, 0, 1, 1, 0]:
        np.testing.assert_array_equal(a, b)
        a, b = fast.step(action)[0], general.step(action)[0]
    env = make_pixel_env("pendulum", preprocess=task_preprocess("pendulum", "area"))
    obs, _ = env.reset(seed=0)
    frame = np.asarray(env.unwrapped.render())
    np.testing.assert_array_equal(obs[..., 6:], preprocess_frame(frame, 84, 84,
                                                                 filter="area")[..., :3])


def test_the_cartpole_crop_holds_everything_the_task_draws():
    (height, width), crop = TASK_CROPS["cartpole"]
    env = gym.make("CartPole-v1", render_mode="rgb_array")
    env.reset(seed=0)
    for state in [(x, 0.0, th, 0.0) for x in (-2.4, 0.0, 2.4) for th in (-0.21, 0.0, 0.21)]:
        env.unwrapped.state = np.array(state)
        frame = env.render()
        assert frame.shape[:2] == (height, width)
        drawn = np.where((frame < 250).any(axis=(1, 2)))[0]
        assert crop.y <= drawn.min() and drawn.max() < crop.y + crop.height, state


def test_bad_task_preprocess_is_refused_naming_it():
    with pytest.raises(ValueError, match=r"crop: task 'pendulum' has no crop window"):
        task_preprocess("pendulum", "area", crop=True)
    with pytest.raises(ValueError, match=r"filter = 'bilinear'"):
        task_preprocess("cartpole", "bilinear")
    with pytest.raises(ValueError, match=r"minigrid-empty draws its 84x84 view directly"):
        make_pixel_env("minigrid-empty", preprocess=task_preprocess("minigrid-empty", "area"))


def darkness(rgb: np.ndarray) -> np.ndarray:
    """765 - (R + G + B): zero on CartPole's white background."""
    return 765 - rgb[..., :3].astype(np.int64).sum(-1)


def test_thin_pole_keeps_its_share_with_area_and_aliases_with_nearest():
    """Move the upright cart across one output column in 12 steps. The pole (10 px wide, 7.1 px
    per output column) covers 1 or 2 sampled columns with nearest, so its energy in the picture
    jumps by 2x; the area filter keeps the source's energy within the box-size ripple."""
    env = gym.make("CartPole-v1", render_mode="rgb_array")
    env.reset(seed=0)
    lo, hi = area_bounds(400, 0, 84)
    rows = [y for y in range(84) if lo[y] >= 168 and hi[y] <= 280]  # above the cart
    r0, r1 = lo[rows[0]], hi[rows[-1]]
    scale = 600 / 4.8  # CartPole's pixels per metre
    energy: dict[str, list[float]] = {"nearest": [], "area": []}
    truth = []
    for i in range(12):
        env.unwrapped.state = np.array([0.3 + i * (600 / 84 / 12) / scale, 0.0, 0.0, 0.0])
        frame = env.render()
        truth.append(darkness(frame[r0:r1]).sum() / ((600 / 84) * (400 / 84)))
        for name in energy:
            out = preprocess_frame(frame, 84, 84, filter=name)[rows[0]:rows[-1] + 1]
            energy[name].append(darkness(out).sum())
            columns = darkness(out).sum(axis=0)
            assert columns.max() > 0, (name, i)  # the pole is somewhere in the picture
    truth, area, nearest = (np.array(v) for v in (truth, energy["area"], energy["nearest"]))
    assert np.all(np.abs(area / truth - 1) < 0.1), area / truth
    assert np.max(np.abs(nearest / truth - 1)) > 0.25, nearest / truth
    assert nearest.max() / nearest.min() >= 1.9 and area.max() / area.min() < 1.15


def test_one_pixel_track_line_vanishes_with_nearest_and_stays_with_area():
    env = gym.make("CartPole-v1", render_mode="rgb_array")
    env.reset(seed=0)
    env.unwrapped.state = np.array([2.0, 0.0, 0.0, 0.0])  # the cart far right
    frame = env.render()
    left = slice(0, 20)  # output columns showing only the track
    assert darkness(frame[:, :140]).sum(axis=1).max() == 765 * 140  # one black source row
    nearest = darkness(preprocess_frame(frame, 84, 84)[:, left])
    area = darkness(preprocess_frame(frame, 84, 84, filter="area")[:, left])
    assert nearest.sum() == 0
    row = area.sum(axis=1)
    assert np.count_nonzero(row) == 1 and area[row.argmax()].min() >= 765 // 5 - 3


def test_export_carries_the_runs_preprocess_and_the_device_sees_the_training_pixels(
        tmp_path, capsys):
    """Training pixels (area, CartPole's band) == the exported bundle's GL preprocess pass."""
    from device.command_line import main
    from device.gl.executor import GLExecutor
    from shaders.bundle import Bundle
    from shaders.encoder_file import EncoderFile
    from shaders.spec import get_preset
    from shaders.weights import random_weights

    pre = task_preprocess("cartpole", "area", crop=True)
    spec = get_preset("miniconv-4")
    EncoderFile(spec, random_weights(spec, np.random.default_rng(0)),
                metadata={"task": "cartpole", "preprocess": pre.to_dict()}).save(tmp_path / "run")
    assert main(["export", str(tmp_path / "run"), "--profile", "pi-zero-2w", "--out",
                 str(tmp_path / "b")]) == 0
    assert "area preprocess, crop [0, 160, 600, 168]" in capsys.readouterr().out
    bundle = Bundle.load(tmp_path / "b")
    assert bundle.manifest["preprocess"]["taps"] == [3, 8]  # 168 rows: 2, 3 for 1.1x (185)
    env = PixelObservation(gym.make("CartPole-v1", render_mode="rgb_array"), preprocess=pre)
    obs, _ = env.reset(seed=5)
    with GLExecutor(bundle) as gl:
        for action in [0, 1, 1, 0, 1]:
            gl.upload_frame(np.ascontiguousarray(env.unwrapped.render()))
            gl.preprocess(None)
            np.testing.assert_array_equal(gl.read_stack_frame(spec.frame_stack - 1)[..., :3], obs)
            obs = env.step(action)[0]
    # A run without a recorded preprocess exports today's nearest, whole-frame pass.
    EncoderFile(spec, random_weights(spec, np.random.default_rng(0))).save(tmp_path / "old")
    assert main(["export", str(tmp_path / "old"), "--profile", "llvmpipe", "--out",
                 str(tmp_path / "ob")]) == 0
    assert Bundle.load(tmp_path / "ob").manifest["preprocess"]["filter"] == "nearest"


def test_server_only_mode_preprocesses_frames_as_the_run_recorded(tmp_path):
    """A run whose encoder.json records area + CartPole's band: the server-only handler turns a
    raw frame into exactly the training observation."""
    from collections import deque

    from bridge import Data, Frame, PixelFormat
    from shaders.encoder_file import EncoderFile
    from trainer.library.serve.handler import Session
    from trainer.library.serve.heads import HeadHandler, PolicyHead
    from trainer.library.training import TrainConfig, train

    out = tmp_path / "run"
    train(TrainConfig(steps=64, out=str(out), n_envs=1, progress=False, tensorboard=False))
    pre = task_preprocess("cartpole", "area", crop=True)
    saved = EncoderFile.load(out)
    saved.metadata["preprocess"] = pre.to_dict()
    saved.save(out)
    head = PolicyHead.load(out)
    assert head.preprocess == pre
    env = make_pixel_env("cartpole", preprocess=pre)
    obs, _ = env.reset(seed=6)
    frame = np.ascontiguousarray(env.unwrapped.render())
    handler = HeadHandler(head, "server-only")
    got = handler.prepare(Session(bridge=None, state=deque()),
                          Data(0, 0, Frame(frame, PixelFormat.RGB8)))
    np.testing.assert_array_equal(got, obs)
