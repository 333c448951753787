"""The device's run loop: capture -> encode -> DATA -> ACTION before a deadline -> actuate.

A decision whose ACTION misses the deadline uses the local fallback and is counted; a lost
server is reconnected in the background with exponential backoff while decisions go on with the
fallback. A refusal no retry can mend (a wrong key or device id, a refused bundle, a hub that
refuses the NKey: ``bridge.FINAL_CODES``, ``bridge.AccessRefused``) is not retried: it raises
:class:`ServerRefused` from `connect_first` or the next `step`, in one line.

Every decision is counted once by its outcome: ``decisions = actions + timeouts +
disconnected + interrupted`` (the last: a stop arrived while its DATA awaited an answer), so
nothing is silently lost.

A frame whose shape differs from the last one is a capture mode change: the crop is derived
again for the new size and the encoder's frame stack starts over, so no stacked observation
mixes frames of two modes.

With a crop check (:mod:`device.crop_check`) a crop that no longer holds the task's window (the
window was moved) is detected by its border: decisions pause (held keys released, each frame
counted in ``crop_lost``) until the window is found again nearby and the crop moves there.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bridge import (
    AccessRefused,
    ConnectionClosed,
    Data,
    ErrorCode,
    FeatureMap,
    Frame,
    PixelFormat,
    RemoteError,
)
from device.actuate import ActionSink, as_sink
from device.bounded import RateLimit, RingBuffer, as_ring
from device.capture.source import CapturedFrame, FrameSource, NoSignal, UYVYFrame
from device.crop_check import CropCheck
from device.executors import UYVYExecutor
from device.hid.mapping import WindowMove
from shaders.preprocess import CropWindow

log = logging.getLogger(__name__)

CLOSE_TIMEOUT_S = 2.0
"""How long closing the server connection may take when the device stops."""
LOG_REPEAT_S = 60.0
"""A repeated INFO/WARNING line (reconnect tries, fallback entered/left, mode changes) passes at
most once per this many seconds; the repeats in between go to DEBUG and are counted."""

Connector = Callable[[], Awaitable[Any]]
CropRule = Callable[[int, int], "CropWindow | None"]

#: What to check, by the server's ERROR code, when it refuses the device for good.
REFUSAL_HINTS = {
    ErrorCode.AUTH_FAILED: "[server] device_id and key_file must match an entry of the "
                           "server's key store (`pinfactory keys new`)",
    ErrorCode.UNSUPPORTED_VERSION: "the device and the server speak different protocol "
                                   "versions; update the older one",
    ErrorCode.BUNDLE_REFUSED: "[encoder] bundle must be exported from the run the server "
                              "serves (`pinfactory export RUN`)",
}


class ServerRefused(RuntimeError):
    """The policy server (or the hub before it) refused this device for a reason no retry
    with the same settings can mend; the message is one line with the reason and what to
    check. ``device run`` stops on it with exit status 2."""


def refusal(exc: BaseException | None) -> ServerRefused | None:
    """The :class:`ServerRefused` that ``exc`` (a connect or request failure) amounts to, or
    None for a failure a retry may mend (a server that cannot be reached, a lost link)."""
    if isinstance(exc, RemoteError) and exc.final:
        code = ErrorCode(exc.code)
        return ServerRefused(f"the policy server refused this device ({code.name}): "
                             f"{exc.message}; {REFUSAL_HINTS[code]}")
    if isinstance(exc, AccessRefused):
        return ServerRefused(f"{exc}; [server] hub_seed_file must be the NKey seed the hub "
                             "knows this device by (`pinfactory nexus add-device`)")
    return None


def _ended_by(conn: Any) -> ServerRefused | None:
    """The refusal that closed ``conn`` (an ERROR it was sent, a hub's refusal), if any."""
    return refusal(getattr(conn, "remote_error", None)) or refusal(getattr(conn, "refused", None))


@dataclass
class Fallback:
    """What to do when no ACTION arrives in time: "hold" the last action, "noop" (a fixed
    action), or "local" (a small policy on the device: features -> action)."""

    kind: str = "hold"
    noop_action: Any = 0
    local_policy: Callable[[np.ndarray], Any] | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("hold", "noop", "local"):
            raise ValueError(f"fallback = {self.kind!r}: must be 'hold', 'noop' or 'local'")
        if self.kind == "local" and self.local_policy is None:
            raise ValueError("fallback = 'local' needs a local_policy")

    def action(self, last: Any, features: np.ndarray | None) -> Any:
        if self.kind == "local" and features is not None:
            return self.local_policy(features)
        if self.kind == "hold" and last is not None:
            return last
        return self.noop_action


@dataclass
class RunStats:
    """Counters of one run, and its latest latency samples in fixed-size ring buffers.

    ``latency_ms`` and ``encode_ms`` are :class:`~device.bounded.RingBuffer`s of the last
    ``DEFAULT_CAPACITY`` (4096) decisions: a run of months holds 2 x 32 KiB of samples, and
    the summary's percentiles are exact over that window (not the whole run). A list passed in
    is turned into one.
    """

    decisions: int = 0
    actions: int = 0
    timeouts: int = 0
    disconnected: int = 0
    interrupted: int = 0  # DATA sent, then the run was stopped before its answer came
    no_signal: int = 0
    reconnects: int = 0
    mode_changes: int = 0
    crop_lost: int = 0  # frames not encoded: the crop no longer held the task's window
    crop_moves: int = 0  # times the window was found again and the crop moved to it
    repeats_skipped: int = 0  # frames identical to the last one decided on, not decided on
    bytes_sent: int = 0
    latency_ms: RingBuffer = field(default_factory=RingBuffer)
    encode_ms: RingBuffer = field(default_factory=RingBuffer)

    def __post_init__(self) -> None:
        self.latency_ms = as_ring(self.latency_ms)
        self.encode_ms = as_ring(self.encode_ms)

    def summary(self) -> dict[str, Any]:
        """Counters, and latency p50/p95 and encode median over the latest samples."""
        return {
            "decisions": self.decisions, "actions": self.actions, "timeouts": self.timeouts,
            "disconnected": self.disconnected, "interrupted": self.interrupted,
            "no_signal": self.no_signal,
            "reconnects": self.reconnects, "mode_changes": self.mode_changes,
            "crop_lost": self.crop_lost, "crop_moves": self.crop_moves,
            "repeats_skipped": self.repeats_skipped,
            "bytes_per_decision": self.bytes_sent / self.decisions if self.decisions else 0,
            "latency_ms_p50": self.latency_ms.percentile(50),
            "latency_ms_p95": self.latency_ms.percentile(95),
            "encode_ms_median": self.encode_ms.median(),
        }


def _crop_str(crop: Any) -> str:
    return f"[{crop.x}, {crop.y}, {crop.width}, {crop.height}]"


class DeviceRuntime:
    """One device: a frame source, an encoder (None in server-only mode) and an action sink.

    `connect` opens a bridge connection (e.g. `functools.partial(bridge.connect_tcp, ...)`).
    `sink` is an :class:`~device.actuate.ActionSink` (a plain callable is wrapped in one).
    `crop` is a window, or a function of the frame's (height, width) giving one (or None for
    the whole frame): it is called again whenever the frame size changes. `crop_check` (a
    :class:`~device.crop_check.CropCheck`, or True for the default one) checks every crop
    against the border it had when it was set.
    """

    def __init__(self, source: FrameSource, encoder: Any | None,
                 sink: ActionSink | Callable[[Any], Any], connect: Connector, *,
                 deadline_s: float = 0.1, fallback: Fallback | None = None,
                 crop: CropWindow | CropRule | None = None, stream_id: int = 0,
                 backoff_initial_s: float = 0.05, backoff_max_s: float = 2.0,
                 on_decision: Callable[[dict], None] | None = None,
                 crop_check: CropCheck | bool | None = None,
                 skip_repeats_s: float = 0.0) -> None:
        if deadline_s <= 0:
            raise ValueError(f"deadline_s = {deadline_s}: must be > 0")
        if skip_repeats_s < 0:
            raise ValueError(f"skip_repeats_s = {skip_repeats_s}: must be >= 0")
        self.source = source
        self.encoder = encoder
        self.sink = as_sink(sink)
        self.connect = connect
        self.deadline_s = deadline_s
        self.fallback = fallback or Fallback()
        self._crop_rule = crop if callable(crop) else None
        self.crop: CropWindow | None = None if callable(crop) else crop
        self._frame_shape: tuple[int, ...] | None = None
        # the crop and the screen's (width, height) at the first frame: where a pointer
        # policy's targets were aimed (see _aim_sink)
        self._window_at_start: tuple[tuple[int, int, int, int], tuple[int, int]] | None = None
        self.stream_id = stream_id
        self.backoff = (backoff_initial_s, backoff_max_s)
        self.on_decision = on_decision
        self.stats = RunStats()
        self._released_without_signal = False
        self._conn: Any = None
        self._reconnect_task: asyncio.Task | None = None
        self._last_action: Any = None
        self.last_frame: CapturedFrame | UYVYFrame | None = None  # the latest captured frame
        self._seq = 0
        self._ever_connected = False
        self.last_problem: str | None = None
        """Why the latest decision on the fallback had no ACTION (for the run's last line)."""
        self._log_limit = RateLimit(LOG_REPEAT_S)
        self._on_fallback = False
        self._fallback_run = 0
        self.crop_check = CropCheck() if crop_check is True else (crop_check or None)
        self._crop_lost = False
        self.skip_repeats_s = skip_repeats_s
        self._decided_on: np.ndarray | None = None  # the last frame decided on (skip_repeats_s)
        self._decided_at = 0.0

    @property
    def last_action(self) -> Any:
        """The action the sink last sent (None before the first decision)."""
        return self._last_action

    @property
    def connected(self) -> bool:
        """Whether a connection to the policy server is open now."""
        return self._conn is not None and not self._conn.closed

    @property
    def mode(self) -> str:
        return "split" if self.encoder is not None else "server-only"

    async def _reconnect(self) -> None:
        """Connect, retrying with backoff what a retry may mend; raises ServerRefused (or a
        settings mistake, such as a key the server asks for and the config lacks) at once."""
        delay = self.backoff[0]
        while True:
            try:
                self._conn = await self.connect()
                if self._ever_connected:
                    self.stats.reconnects += 1
                self._ever_connected = True
                self._log_limit.reset("unreachable")
                self._note(logging.INFO, "connected", "connected to the policy server")
                return
            except (OSError, ConnectionClosed, RemoteError, asyncio.TimeoutError) as exc:
                refused = refusal(exc)
                if refused is not None:
                    raise refused from None
                self.last_problem = f"policy server unreachable ({exc or type(exc).__name__})"
                self._note(logging.WARNING, "unreachable",
                           "policy server unreachable (%s); retrying in %.2fs",
                           exc or type(exc).__name__, delay)
                await asyncio.sleep(delay)
                delay = min(delay * 2, self.backoff[1])

    def _ensure_connection(self) -> None:
        """Start reconnecting when there is no open connection; raises the refusal that
        ended the last connection or connecting (it is not retried)."""
        task = self._reconnect_task
        if task is not None and task.done() and not task.cancelled() and task.exception():
            raise task.exception()
        if self._conn is not None and self._conn.closed:
            refused = _ended_by(self._conn)
            if refused is not None:
                raise refused
        if (self._conn is None or self._conn.closed) and (task is None or task.done()):
            self._conn = None
            self._reconnect_task = asyncio.ensure_future(self._reconnect())

    async def connect_first(self, timeout: float = 10.0) -> None:
        """Connect before the first decision (so a run does not start on the fallback);
        asyncio.TimeoutError after ``timeout`` (reconnecting goes on), ServerRefused at once."""
        self._ensure_connection()
        try:
            await asyncio.wait_for(asyncio.shield(self._reconnect_task), timeout)
        except asyncio.TimeoutError:
            self.last_problem = self.last_problem or f"no connection within {timeout:g} s"
            raise

    def _observation(self, frame: CapturedFrame | UYVYFrame) -> tuple[Any, np.ndarray | None]:
        if self.encoder is not None:
            if isinstance(frame, UYVYFrame) and isinstance(self.encoder, UYVYExecutor):  # on GPU
                features = self.encoder.push_uyvy(frame.uyvy, frame.encoding, self.crop)
            else:
                features = self.encoder.push_frame(frame.pixels, self.crop)
            return FeatureMap(features, 1.0 / 255.0), features
        pixels = frame.pixels
        if self.crop is not None:
            c = self.crop
            pixels = pixels[c.y:c.y + c.height, c.x:c.x + c.width]
        fmt = PixelFormat.RGBA8 if pixels.shape[2] == 4 else PixelFormat.RGB8
        return Frame(np.ascontiguousarray(pixels), fmt), None

    async def step(self) -> dict | None:
        """One decision; returns its record, or None when there was no signal."""
        try:
            frame = await self.source.next_frame()
        except NoSignal as exc:
            self.stats.no_signal += 1
            if not self._released_without_signal:
                # the change is news (a warning, once); its repeats are not
                self._note(logging.WARNING, "no-picture", "no picture, decisions paused: %s", exc)
                # No picture, no decisions: the last action's keys must not stay held.
                self.sink.release_all()
                self._released_without_signal = True
            else:
                log.debug("%s", exc)
            return None
        if self._released_without_signal:
            self._note(logging.INFO, "picture-back", "picture back, decisions resume")
        self._released_without_signal = False
        if self._is_repeat(frame):
            self.stats.repeats_skipped += 1
            return None
        t0 = time.perf_counter()
        self.last_frame = frame
        self._follow_mode(frame.shape)
        if not self._follow_crop(frame):
            return None
        body, features = self._observation(frame)
        t_encoded = time.perf_counter()
        self._ensure_connection()
        self.stats.decisions += 1
        self._seq += 1
        record: dict[str, Any] = {"seq": self._seq, "frame": frame.index}
        action = None
        conn = self._conn
        if conn is None:
            self.stats.disconnected += 1
            record["outcome"] = "disconnected"
        else:
            data = Data(self.stream_id, self._seq, body)
            self.stats.bytes_sent += body.data.nbytes
            try:
                reply = await conn.request(data, timeout=self.deadline_s)
                action = reply.value
                self.stats.actions += 1
                record["outcome"] = "action"
            except (asyncio.TimeoutError, TimeoutError):
                self.stats.timeouts += 1
                self.last_problem = f"no ACTION within the {self.deadline_s * 1e3:g} ms deadline"
                record["outcome"] = "timeout"
            except (ConnectionClosed, RemoteError, OSError) as exc:
                self.stats.disconnected += 1
                refused = refusal(exc) or _ended_by(conn)
                if refused is not None:  # counted, and the run stops: no retry mends it
                    raise refused from None
                self._note(logging.WARNING, "lost", "lost the policy server: %s", exc)
                self.last_problem = f"lost the policy server ({exc})"
                self._conn = None
                record["outcome"] = "disconnected"
            except BaseException:  # a stop signal or a cancel: that decision never acts
                self.stats.interrupted += 1
                raise
        if action is None:
            action = self.fallback.action(self._last_action, features)
        self._follow_fallback(record["outcome"])
        self.sink.send(action)
        self._last_action = action
        t_done = time.perf_counter()
        self.stats.encode_ms.append((t_encoded - t0) * 1e3)  # ring buffers: bounded
        self.stats.latency_ms.append((t_done - t0) * 1e3)
        record.update(latency_ms=(t_done - t0) * 1e3, action=action)
        if self.on_decision:
            self.on_decision(record)
        return record

    def _is_repeat(self, frame: CapturedFrame | UYVYFrame) -> bool:
        """With `skip_repeats_s`: whether `frame` is byte for byte the last frame decided on,
        less than `skip_repeats_s` after that decision. A host that waits for each key (a
        turn-based game) shows the same picture until the last key lands, and a decision on
        it would press again; the hold ends the skipping where an action left the picture
        as it was (walking into a wall), so the policy decides on it again."""
        if not self.skip_repeats_s:
            return False
        data = frame.uyvy if isinstance(frame, UYVYFrame) else frame.pixels
        now = time.monotonic()
        last = self._decided_on
        if (last is not None and now - self._decided_at < self.skip_repeats_s
                and last.shape == data.shape and np.array_equal(last, data)):
            return True
        self._decided_on, self._decided_at = np.array(data, copy=True), now
        return False

    def _note(self, level: int, key: str, msg: str, *args: Any) -> None:
        """Log a change at ``level``, at most once per ``LOG_REPEAT_S`` per ``key``; the
        repeats in between go to DEBUG, and the next line that passes says how many."""
        held = self._log_limit.allow(key)
        if held is None:
            log.debug(msg, *args)
            return
        if held:
            msg, args = msg + " (%d more like it since the last)", (*args, held)
        log.log(level, msg, *args)

    def _follow_fallback(self, outcome: str) -> None:
        """INFO when decisions start and stop using the fallback (not for each decision)."""
        on_fallback = outcome != "action"
        if on_fallback:
            self._fallback_run += 1
        if on_fallback == self._on_fallback:
            return
        self._on_fallback = on_fallback
        if on_fallback:
            self._note(logging.INFO, "fallback-entered", "fallback %r entered: %s",
                       self.fallback.kind, outcome)
        else:
            self._note(logging.INFO, "fallback-left", "fallback left after %d decisions",
                       self._fallback_run)
            self._fallback_run = 0

    def _follow_mode(self, shape: tuple[int, ...]) -> None:
        if shape == self._frame_shape:
            return
        if self._frame_shape is not None:
            self.stats.mode_changes += 1
            self._note(logging.INFO, "mode", "capture mode changed: %dx%d -> %dx%d",
                       self._frame_shape[1], self._frame_shape[0], shape[1], shape[0])
            if self.encoder is not None:
                self.encoder.reset()
        self._frame_shape = shape
        if self._crop_rule is not None:
            self.crop = self._crop_rule(shape[0], shape[1])
        if self.crop_check is not None:
            self.crop_check.forget()  # the (new) crop's border is recorded at this frame
            self._crop_lost = False
        self._aim_sink()

    def _aim_sink(self) -> None:
        """Tell the sink where the task's window is now against where it was at the first
        frame (a pointer aimed at the screen follows the window: `WindowMove`)."""
        if self.crop is None or self._frame_shape is None:
            return
        c, screen = self.crop, (self._frame_shape[1], self._frame_shape[0])
        window = (c.x, c.y, c.width, c.height)
        if self._window_at_start is None:
            self._window_at_start = (window, screen)
            return
        follow = getattr(self.sink, "follow_window", None)
        if follow is not None:
            follow(WindowMove(*self._window_at_start, window, screen))

    def _follow_crop(self, frame: CapturedFrame | UYVYFrame) -> bool:
        """False while the crop no longer holds the task's window (nothing is encoded or
        sent; held keys are released once); moves the crop where the window was found."""
        check = self.crop_check
        if check is None or self.crop is None:
            return True
        verdict = check.check(frame, self.crop)
        if verdict.state == "ok":
            return True
        if verdict.state == "moved" and not self._encoder_takes(check.crop_at(
                verdict.offset, verdict.size)):
            check.lost = True  # found, but larger than the bundle's pass reads: stay paused
            self._note(logging.WARNING, "crop-too-large", "window found again at crop %s, "
                       "drawn larger than this bundle's area pass reads; decisions stay "
                       "paused (export the run again for this window size)",
                       _crop_str(check.crop_at(verdict.offset, verdict.size)))
            verdict = replace(verdict, state="lost", checked=False)
        if verdict.state == "moved":
            old, self.crop = self.crop, check.crop_at(verdict.offset, verdict.size)
            self.stats.crop_moves += 1
            self._crop_lost = False
            self._log_limit.reset("crop-lost")
            self._note(logging.INFO, "crop-moved", "window found again: crop %s -> %s "
                       "(border mismatch inner %.1f, outer %.1f); decisions resume",
                       _crop_str(old), _crop_str(self.crop), *verdict.mismatch)
            self._aim_sink()
            if self.encoder is not None:  # no stacked observation mixes the two places
                self.encoder.reset()
            return True
        self.stats.crop_lost += 1
        if not self._crop_lost:
            self.sink.release_all()  # no window, no decisions: nothing stays held
            self._crop_lost = True
        if verdict.checked:
            self._note(logging.WARNING, "crop-lost", "crop %s no longer holds the task's "
                       "window (border mismatch inner %.1f, outer %.1f > %.1f); decisions "
                       "paused, window not found within ±%d px", _crop_str(self.crop),
                       *verdict.mismatch, check.lost_threshold, check.search)
        return False

    def _encoder_takes(self, crop: CropWindow) -> bool:
        """Whether the encoder's preprocess pass can read ``crop`` of the current frames."""
        takes = getattr(self.encoder, "takes_crop", None)
        if takes is None or self._frame_shape is None:
            return True
        return bool(takes(crop, self._frame_shape[0], self._frame_shape[1]))

    async def run(self, decisions: int | None = None,
                  until: Callable[[], bool] | None = None) -> RunStats:
        """Run `decisions` decisions (or until `until()` is true)."""
        while decisions is None or self.stats.decisions < decisions:
            if until is not None and until():
                break
            await self.step()
        return self.stats

    async def close(self) -> None:
        """Release everything the sink holds, close the connection, then the sink."""
        if self._reconnect_task and not self._reconnect_task.done():
            self._reconnect_task.cancel()
        self.sink.release_all()  # first: whatever happens to the connection, nothing stays held
        if self._conn is not None and not self._conn.closed:
            # A server that stopped reading must not hold the device's exit.
            with contextlib.suppress(asyncio.TimeoutError, TimeoutError):
                await asyncio.wait_for(self._conn.close("device stopping"), CLOSE_TIMEOUT_S)
        self.sink.close()
