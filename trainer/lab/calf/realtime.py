"""Real-time deployment: environment and policy as separate processes over the bridge.

The **policy service** (``TickedPolicy``, a ``trainer.library.serve`` handler run by ``pinfactory
serve RUN --handler calf``) answers bridge sessions. Each DATA stream is one episode: the first DATA
of a new stream resets the policy's state (frame stack, actions sent, LSTM) and is answered at
once; from then on the service decides once a control period, from the newest observation
that has arrived (stale arrivals are dropped), and sends an ACTION echoing that observation's
``(stream, seq, t_send_ns)`` -- the virtual clock's rule, in real time. A session that sends
nothing for ``idle_s`` stops being ticked (its next DATA starts afresh).

The **environment loop** (``run_episodes``) runs on the edge side, behind a ``WallClockShim``
that applies the link model to every packet: per episode it sends the initial observation
and starts its clock; at every control tick it sends the observation of that tick as DATA,
applies the newest ACTION that has arrived (holding the last one, and the default action
before any has arrived, as the virtual clock does) and steps the environment, whose new
state is held until the next tick, the time it describes. End-to-end latency is
measured per decision when it is first applied: edge clock now minus the echoed
``t_send_ns`` of the observation it was decided on.
Decisions on the reset observation are not timed (nor are they in the virtual clock).

With an action schedule of ``L`` periods (``action_schedule_ms``, see
``trainer.lab.calf.virtual_clock``) the environment applies, at tick ``k``, the newest ACTION
decided on the observation of tick ``k - L`` if it has arrived (with plans of ``H`` actions:
the newest plan covering ``k``); one that arrives after its tick is counted late, a tick
without its action holds the last one, and until the first scheduled action applies,
actions apply as they arrive. The
echoed observation ``seq`` is the environment's own tick count, so no shared clock is needed.

The observation's age (a feature of the augmentation) is server clock minus ``t_send_ns``,
which needs the two processes to share a clock (they do on one host). By default it is
rounded up to whole control periods, as the virtual clock counts it (``tick_age``): a policy
trained on whole-period ages does markedly worse on the raw continuous ones.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from bridge import Action, Connection, Data, Vector
from bridge.transports import Endpoint, get_transport
from trainer.lab.calf.augment import Augmenter
from trainer.lab.calf.calf_envs import EnvSpec, make_base_env
from trainer.lab.calf.inbox import ActionInbox
from trainer.lab.calf.policy import PolicyRunner
from trainer.lab.calf.virtual_clock import default_action_for, plan_entries, schedule_ticks
from trainer.library.net.models import EdgeModel
from trainer.library.net.tracer import LatencyTracer
from trainer.library.net.wallclock import WallClockShim
from trainer.library.serve.handler import Handler, Session

Transport = Literal["udp", "tcp"]
_NS = 1_000_000


@dataclass
class _Session:
    runner: PolicyRunner
    augmenter: Augmenter
    stream: int = -1
    latest: Data | None = None
    latest_recv_ns: int = 0
    age_origin_ns: int = 0
    last_data_ns: int = 0
    timer: asyncio.TimerHandle | None = None
    next_tick: float = 0.0
    starter: Action | None = None
    expired: bool = False


class TickedPolicy(Handler):
    """The policy side: a server handler that decides once per control period."""

    kind = "calf"

    def __init__(self, runner: PolicyRunner, spec: EnvSpec, idle_s: float = 1.0,
                 tick_age: bool = True, action_schedule_ms: float = 0.0,
                 plan_length: int = 1) -> None:
        base = make_base_env(spec)
        self._spaces = (base.observation_space, base.action_space)
        base.close()
        self._runner = runner
        self._spec = spec
        self._tick_age = tick_age
        self._period_s = spec.period_ms / 1000.0
        self._schedule_ticks = schedule_ticks(action_schedule_ms, spec.period_ms)
        self._plan_length = plan_length
        self._idle_ns = int(max(idle_s, 10 * self._period_s) * 1e9)
        self.decisions = 0

    @classmethod
    def load(cls, run_dir: Path, tick_age: bool = True, actions: str = "",
             trust_pickle: bool = False) -> TickedPolicy:
        """The policy of a CALF training run (``config.json`` and ``model.json`` +
        ``model.safetensors``; SB3's ``model.zip`` only with ``trust_pickle``)."""
        from trainer.lab.calf.calf_envs import env_spec
        from trainer.lab.calf.calf_training import load_run_config

        cfg = load_run_config(run_dir)
        spec = env_spec(cfg.env)
        runner = PolicyRunner(run_dir / "model.zip", spec, actions, trust_pickle)
        return cls(runner, spec, tick_age=tick_age, **cfg.delivery())

    def open(self, session: Session) -> _Session:
        aug = Augmenter(*self._spaces, period_ms=self._spec.period_ms,
                        schedule_ticks=self._schedule_ticks,
                        **self._spec.augmentation(scheduled=self._schedule_ticks > 0))
        return _Session(self._runner.fork(), aug)

    def close(self, session: Session) -> None:
        st: _Session = session.state
        if st.timer is not None:
            st.timer.cancel()
            st.timer = None

    def describe(self) -> dict[str, Any]:
        return {"env": self._spec.name, "period_ms": self._spec.period_ms}

    def summary(self) -> dict[str, Any]:
        return {"decisions": self.decisions}

    def handle(self, session: Session, data: Data) -> None:
        """Take the observation in; ACTIONs go out on the tick."""
        now = time.monotonic_ns()
        st: _Session = session.state
        if st.expired:
            st = session.state = self.open(session)
        st.last_data_ns = now
        if data.stream_id < st.stream:
            return None
        if not isinstance(data.body, Vector):
            raise ValueError(f"DATA body {type(data.body).__name__} is not a state Vector")
        obs = data.body.data
        if data.stream_id > st.stream:
            st.stream, st.latest, st.latest_recv_ns = data.stream_id, data, now
            st.age_origin_ns = data.t_send_ns
            st.runner.reset()
            st.augmenter.reset(obs)
            st.starter = None
            if st.timer is not None:
                st.timer.cancel()
            st.next_tick = asyncio.get_running_loop().time()
            self._tick(session, st)
            return None
        if st.latest is not None and data.seq <= st.latest.seq:
            if data.seq == 0 and st.starter is not None and st.latest.seq == 0:
                session.send(st.starter)  # the environment is still waiting for it
            return None
        st.latest, st.latest_recv_ns, st.age_origin_ns = data, now, data.t_send_ns
        st.augmenter.receive(obs)
        return None

    def _tick(self, session: Session, st: _Session) -> None:
        st.timer = None
        now = time.monotonic_ns()
        if session.closed or now - st.last_data_ns > self._idle_ns or st.latest is None:
            st.expired = True
            return
        st.next_tick += self._period_s
        st.timer = asyncio.get_running_loop().call_at(st.next_tick, self._tick, session, st)
        latest = st.latest
        starter = bool(self._schedule_ticks) and latest.seq == 0
        if starter and st.starter is not None:
            return  # under a schedule the reset observation gets one decision, the starter
        age_ms = (now - st.age_origin_ns) / _NS
        if self._tick_age:
            # As the virtual clock counts it: in whole periods, up to the next environment
            # tick, the first at which this decision can be applied.
            age_ms = math.ceil(age_ms / self._spec.period_ms - 1e-6) * self._spec.period_ms
        obs = st.augmenter.observe(age_ms, latest.seq)
        action = st.runner.act(obs)
        entries = plan_entries(action, self._plan_length, self._spaces[1])
        st.augmenter.sent(entries, 0 if starter else latest.seq + self._schedule_ticks)
        reply = Action(st.stream, latest.seq, action, latest.t_send_ns, st.latest_recv_ns,
                       time.monotonic_ns())
        if starter:
            st.starter = reply
        session.send(reply)
        self.decisions += 1


@dataclass
class RealtimeEpisode:
    """One real-time episode as the environment saw it."""

    episode_return: float
    steps: int
    success: bool
    latencies_ms: list[float] = field(default_factory=list)
    late_ticks: int = 0
    late_actions: int = 0


async def _connect(transport: Transport, address: tuple[str, int]) -> Connection:
    # a datagram HELLO may be lost on an emulated lossy link: short waits, many attempts
    endpoint = Endpoint(*address, handshake_timeout_s=0.5 if transport == "udp" else None,
                        handshake_attempts=20)
    return await get_transport(transport, "transport").connect(endpoint, device_id="calf-env",
                                                               key=None)


async def run_episodes(
    spec: EnvSpec,
    server: tuple[str, int],
    edge: EdgeModel,
    *,
    episodes: int,
    seed: int,
    transport: Transport = "udp",
    max_steps: int | None = None,
    tracer: LatencyTracer | None = None,
    answer_timeout_s: float = 10.0,
    drain_s: float = 1.0,
    action_schedule_ms: float = 0.0,
    plan_length: int = 1,
) -> list[RealtimeEpisode]:
    """Run ``episodes`` real-time episodes against the policy at ``server`` through ``edge``.

    ``action_schedule_ms`` and ``plan_length`` must match the policy's (and its training's).
    """
    env = make_base_env(spec)
    period = spec.period_ms / 1000.0
    results = []
    async with WallClockShim(server, edge, protocol=transport, seed=seed) as shim:
        conn = await _connect(transport, shim.address)
        inbox = ActionInbox(tracer, schedule_ticks(action_schedule_ms, spec.period_ms), plan_length)
        pump = asyncio.ensure_future(inbox.pump(conn))

        async def send(stream: int, seq: int, obs: Any) -> None:
            data = Data(stream, seq, Vector(obs))
            if tracer is not None:
                tracer.data_sent(data)
            await conn.send(data)

        try:
            for ep in range(episodes):
                stream = ep + 1
                inbox.start(stream)
                obs, _ = env.reset(seed=seed + ep)
                await send(stream, 0, obs)
                if inbox.scheduled:  # the episode starts when the starter arrives
                    await inbox.wait_starter(lambda s=stream, o=obs: send(s, 0, o), period,
                                             answer_timeout_s)
                results.append(await _episode(env, spec, inbox, send, stream, period,
                                              max_steps, answer_timeout_s))
            await asyncio.sleep(drain_s)  # let the tracer see answers still in flight
        finally:
            pump.cancel()
            await asyncio.gather(pump, return_exceptions=True)
            await conn.close()
    env.close()
    return results


async def _episode(env, spec: EnvSpec, inbox: ActionInbox, send, stream: int, period: float,
                   max_steps: int | None, answer_timeout_s: float) -> RealtimeEpisode:
    loop = asyncio.get_running_loop()
    late0 = inbox.late
    t0 = loop.time()
    applied: Action | None = None
    value = default_action_for(env.action_space)
    result = RealtimeEpisode(0.0, 0, False)
    reward = 0.0
    k = 0
    pending_obs: Any = None
    while max_steps is None or k < max_steps:
        delay = t0 + k * period - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        elif delay < -period:
            result.late_ticks += 1
        if pending_obs is not None:
            # The state at tick k leaves at tick k, as in the virtual clock (stepping computes
            # it a period ahead of its time).
            await send(stream, k, pending_obs)
        due = inbox.due(k)
        if due is not None:
            packet, value = due
            if packet is not applied:
                applied = packet
                if packet.seq > 0:  # decisions on the reset observation are not timed
                    result.latencies_ms.append((time.monotonic_ns() - packet.t_send_ns) / _NS)
        elif applied is None and loop.time() - t0 > answer_timeout_s:
            raise TimeoutError(f"no ACTION for episode {stream} in {answer_timeout_s} s")
        pending_obs, reward, terminated, truncated, _ = env.step(value)
        k += 1
        result.episode_return += float(reward)
        if terminated or truncated:
            break
    result.steps = k
    result.late_actions = inbox.late - late0
    result.success = spec.succeeded(result.episode_return, float(reward))
    return result
