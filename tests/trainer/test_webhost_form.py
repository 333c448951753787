"""The form environment on the real host: typing, clicking and scrolling actions reach the page
only through HID, the DOM teacher's sequence of them solves login-user, and hard and soft
routing over the typing / clicking / scrolling units run on it."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tests.trainer.webhost_support import require_browser_host

require_browser_host()

import torch  # noqa: E402

from trainer.hosts.webhost.form import UNITS, WAIT, FormEnv, FormTeacher  # noqa: E402
from trainer.hosts.webhost.web_host import WebHost  # noqa: E402
from trainer.lab.web_students.form_units import (  # noqa: E402
    PixelActorCritic,
    form_nets,
    imitate,
    pixel_tensor,
)
from trainer.library.procs import alive  # noqa: E402
from trainer.library.routing.hard import HardConfig, HardRouting  # noqa: E402
from trainer.library.routing.soft import SoftConfig, SoftRouting  # noqa: E402

WHEEL_JS = ("window.__wheel = 0; document.addEventListener('wheel', function (e) {"
            " window.__wheel += e.deltaY > 0 ? 1 : -1; }, true);")


@pytest.fixture(scope="module")
def host():
    h = WebHost("login-user", timeout_s=3.0).start()
    try:
        yield h
    finally:
        pids = h.pids()
        h.stop()
    assert pids and not [p for p in pids if alive(p)]


def _value(env: FormEnv, selector: str) -> str:
    return env.browser.elements(selector)[0]["value"]


def test_typing_clicking_and_scrolling_reach_the_page_through_hid_and_solve_login(host):
    env = FormEnv(host=host)
    try:
        obs, info = env.reset(seed=5)
        assert obs.shape == (105, 80, 3) and env.action_space.n == 1 + 40 + 2 + 2
        user, password = env.values()
        assert f'"{user}"' in info["instruction"] and f'"{password}"' in info["instruction"]
        drv, page = host.driver, host.page
        # wait sends no report at all
        before = drv.delivered
        env.step(WAIT)
        assert drv.delivered == before
        # scrolling: one wheel report, which the page receives as a wheel event (down)
        host.browser.driver.execute_script(WHEEL_JS)
        _, _, _, _, info = env.step(env.action_space.n - 2)
        assert env.kind(env.action_space.n - 2) == "scroll" and drv.delivered == before + 1
        deadline = time.monotonic() + 2.0
        while host.browser.driver.execute_script("return window.__wheel") < 1:
            assert time.monotonic() < deadline, "the page saw no wheel event"
            time.sleep(0.02)
        # the teacher's sequence: click username, type it, click password, type it, login
        teacher = FormTeacher(env)
        kinds, ret = [], 0.0
        ups0, keys0 = page.state()["ups"], page.state()["keyups"]
        for _ in range(5):
            action = teacher.act(info)
            _, reward, terminated, truncated, info = env.step(action)
            kinds.append(info["kind"])
            ret += reward
            if kinds[-1] == "click" and not terminated:
                assert info["clicked"]["id"] in ("username", "password")
            if kinds == ["click", "type"]:
                assert _value(env, "#username") == user and _value(env, "#password") == ""
            if kinds == ["click", "type", "click", "type"]:
                assert _value(env, "#password") == password
            if terminated or truncated:
                break
        state = page.state()
        assert kinds == ["click", "type", "click", "type", "click"]
        assert terminated and ret == 1.0 and state["raw_reward"] > 0
        # every press the page saw came from the HID driver: three clicks, two words
        assert state["ups"] - ups0 == 3 and state["keyups"] - keys0 == len(user) + len(password)
        # the login button kept the focus, but the next episode starts with nothing focused
        again, _ = env.reset(seed=5)
        assert np.array_equal(again, obs)
    finally:
        env.close()


def test_units_can_act_only_through_their_own_kind_of_action():
    net = PixelActorCritic(45, (105, 80), allowed=[0, 41, 42])
    log_probs, value = net(pixel_tensor(np.full((2, 105, 80, 3), 255, np.uint8)))
    probs = log_probs.exp()
    assert torch.allclose(probs.sum(-1), torch.ones(2)) and value.shape == (2,)
    assert probs[:, [0, 41, 42]].sum(-1).min() > 0.999 and probs[:, 1:41].max() == 0


def test_form_env_refuses_bad_settings_and_actions_in_one_line(host):
    with pytest.raises(ValueError, match=r"grid = \(0, 10\): columns must be in 1\.\.160"):
        FormEnv(host=host, grid=(0, 10))
    env = FormEnv(host=host)
    try:
        with pytest.raises(ValueError, match=r"action = 45: out of range 0\.\.44"):
            env.reports(45)
        with pytest.raises(ValueError, match="unit = 'typo'"):
            env.unit_actions("typo")
        assert env.unit_actions("typing") == [0, 41, 42]
        assert env.unit_actions("scrolling") == [0, 43, 44]
        assert len(env.unit_actions("clicking")) == 41
    finally:
        env.close()


def test_hard_and_soft_routing_run_on_the_form_from_an_imitation_warm_start(host):
    torch.set_num_threads(1)

    def env_fn() -> FormEnv:
        return FormEnv(host=host, max_steps=6)

    env = env_fn()
    try:
        teacher, obs, actions = FormTeacher(env), [], []
        o, info = env.reset(seed=1)
        teacher.reset()
        for _ in range(5):
            a = teacher.act(info)
            obs.append(o)
            actions.append(a)
            o, _, _, _, info = env.step(a)
        router, units = form_nets(env)(len(UNITS), int(env.action_space.n))
        accuracy = imitate(router, units, env, obs, actions, updates=20)
        assert set(accuracy) == {"router", *UNITS}
        make = form_nets(env)
        hard = HardRouting(env_fn, HardConfig(k=3, horizon=2, steps=16, n_steps=8, seed=0),
                           to_tensor=pixel_tensor, make_nets=make)
        hard.router_net.load_state_dict(router.state_dict())
        hard.train()
        returns, metrics = hard.evaluate(1, seed=7, env_fn=lambda: env)
        assert len(returns) == 1 and metrics.steps >= 1 and len(hard.history) == 2
        assert metrics.router_fp_per_step == pytest.approx(0.5, abs=0.2)
        soft = SoftRouting(env_fn, SoftConfig(k=3, steps=16, n_steps=8, seed=0),
                           to_tensor=pixel_tensor, make_nets=make)
        soft.train()
        returns, metrics = soft.evaluate(1, seed=7, env_fn=lambda: env)
        assert len(returns) == 1 and metrics.expert_fp_per_step == 3.0
        assert len(soft.history) == 2
    finally:
        env.close()
