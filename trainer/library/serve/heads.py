"""Policy heads loaded from a training run, and the batch handler that serves them.

In split mode a DATA packet carries the device's uint8 feature map; in server-only mode (the
baseline) it carries the raw captured window, which the handler preprocesses, stacks per
session and runs through the whole network. Either way actions are deterministic and
computed in batches.

A bundle is bound to its head: in split mode a device whose HELLO announces another encoder
hash than the run's (``shaders.encoder_file``: another run, another seed, another preset) is
refused before its first packet, and a feature map of another shape at its first DATA, both as
ERROR BUNDLE_REFUSED naming the two hashes; a device that announces none (from before bundle
claims) is served, with a warning.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bridge import BundleClaim, Data, FeatureMap, Frame
from device.bounded import RingBuffer
from shaders.encoder_file import EncoderFile, encoder_hash
from shaders.preprocess import Preprocess, preprocess_frame
from trainer.library.extractor import MiniConvExtractor
from trainer.library.run_files import load_policy
from trainer.library.serve import HEAD_MODES
from trainer.library.serve.handler import BatchHandler, Refused, Session
from trainer.library.training import algo_class, find_extractor

log = logging.getLogger(__name__)


class PolicyHead:
    """The server part of a trained split policy (and, for the baseline, the whole network)."""

    def __init__(self, model: Any) -> None:
        self.model = model
        self.policy = model.policy
        self.policy.set_training_mode(False)
        self.extractor = find_extractor(model)
        if not isinstance(self.extractor, MiniConvExtractor):
            raise ValueError(f"{type(self.extractor).__name__}: only MiniConv policies split "
                             "into a device encoder and a server head")
        self.spec = self.extractor.spec
        self.feature_shape = tuple(self.spec.output_shape)
        self.action_space = model.action_space
        self.preprocess = Preprocess()  # the run's filter and crop (server-only frames)
        self.run = "this policy"  # how refusals name the run (its directory, once loaded)
        # the encoder a device must run (the run's encoder.json's, once loaded)
        self.encoder_hash = encoder_hash(self.spec, self.extractor.encoder.export_weights())

    @classmethod
    def load(cls, run_dir: str | Path, trust_pickle: bool = False) -> PolicyHead:
        """Load `pinfactory train`'s output directory (train.json and the policy's
        model.json + model.safetensors; its SB3 model.zip only with ``trust_pickle``)."""
        d = Path(run_dir)
        if not (d / "train.json").exists() or not any(
                (d / f).exists() for f in ("model.json", "model.zip")):
            raise FileNotFoundError(f"{d}: not a training run (needs train.json and "
                                    "model.json + model.safetensors)")
        algo = json.loads((d / "train.json").read_text())["algo"]
        head = cls(load_policy(d, trust_pickle=trust_pickle, algo=algo_class(algo)))
        head.run = str(d)
        if (d / "encoder.json").exists():
            meta = json.loads((d / "encoder.json").read_text()).get("metadata", {})
            head.preprocess = Preprocess.from_dict(meta.get("preprocess"))
            try:  # what `pinfactory export` compiles bundles from
                head.encoder_hash = EncoderFile.load(d).encoder_hash
            except (OSError, ValueError) as exc:
                log.warning("%s: the encoder files do not load (%s); devices are checked "
                            "against the policy's own encoder", d, exc)
        return head

    @torch.no_grad()
    def act_features(self, features: np.ndarray) -> np.ndarray:
        """(B, K, H', W') uint8 -> (B, ...) actions."""
        x = torch.from_numpy(np.ascontiguousarray(features))
        return self._act(self.extractor.head(x))

    @torch.no_grad()
    def act_observations(self, stacks: np.ndarray) -> np.ndarray:
        """(B, H, W, 3S) uint8 preprocessed observations -> actions, the whole network here."""
        x = torch.from_numpy(np.ascontiguousarray(stacks)).permute(0, 3, 1, 2).float() / 255.0
        return self._act(self.extractor(x))

    def _act(self, features: torch.Tensor) -> np.ndarray:
        p = self.policy
        if hasattr(p, "mlp_extractor"):  # PPO / A2C
            latent = p.mlp_extractor.forward_actor(features)
            return p._get_action_dist_from_latent(latent).get_actions(deterministic=True).numpy()
        if hasattr(p, "q_net"):  # DQN
            return p.q_net.q_net(features).argmax(dim=1).numpy()
        actor = p.actor  # SAC / TD3 / DDPG: squashed actions in [-1, 1]
        if hasattr(actor, "latent_pi"):
            scaled = torch.tanh(actor.mu(actor.latent_pi(features)))
        else:
            scaled = actor.mu(features)
        return p.unscale_action(scaled.numpy())


class HeadHandler(BatchHandler):
    """Serves a ``PolicyHead``: feature maps (``split``) or raw frames (``server-only``)."""

    kind = "heads"

    def __init__(self, head: PolicyHead, mode: str = "split") -> None:
        if mode not in HEAD_MODES:
            raise ValueError(f"mode = {mode!r}: must be one of {', '.join(HEAD_MODES)}")
        self.head = head
        self.mode = mode
        self.preprocess_ms = RingBuffer(10_000)  # fixed size: a server that runs for months

    def open(self, session: Session) -> deque:
        """A session's state: its frame stack (server-only mode)."""
        return deque()

    def prepare(self, session: Session, data: Data) -> np.ndarray:
        body = data.body
        if self.mode == "split":
            if not isinstance(body, FeatureMap):
                raise ValueError(f"observation: split mode takes feature maps, got "
                                 f"{type(body).__name__}")
            if tuple(body.data.shape) != self.head.feature_shape:
                claim = getattr(session.bridge, "bundle", None)
                device = (f"the device's {claim.short}" if claim is not None
                          else "the device announced none")
                raise Refused(f"bundle refused: feature map shape {tuple(body.data.shape)} "
                              f"does not match the policy's {self.head.feature_shape} (encoder "
                              f"{self.head.encoder_hash[:12]} of {self.head.run}; {device})")
            return body.data
        if not isinstance(body, Frame):
            raise ValueError(f"observation: server-only mode takes raw frames, got "
                             f"{type(body).__name__}")
        t0 = time.perf_counter()
        spec = self.head.spec
        pre = self.head.preprocess
        window = pre.window(*body.data.shape[:2])
        rgb = preprocess_frame(body.data, spec.height, spec.width, window, pre.filter)[..., :3]
        frames: deque = session.state
        if not frames:
            frames.extend([rgb] * spec.frame_stack)
        else:
            frames.append(rgb)
            while len(frames) > spec.frame_stack:
                frames.popleft()
        self.preprocess_ms.append((time.perf_counter() - t0) * 1e3)
        return np.concatenate(frames, axis=-1)

    def admit(self, device_id: str, peer: str, bundle: BundleClaim | None) -> str | None:
        """Refuse a device whose bundle is not this run's (split mode), or that encodes at
        all (server-only mode); warn about one that announces no bundle."""
        head = self.head
        if self.mode != "split":
            if bundle is None:
                return None
            return (f"bundle refused: this server takes raw frames (--mode {self.mode}), the "
                    f"device sends features of encoder {bundle.short} ({bundle.profile}); set "
                    "[encoder] mode = \"server-only\" or serve --mode split")
        if bundle is None:
            log.warning("device %r (%s) announced no encoder bundle (a device from before "
                        "bundle claims): its features are not checked against encoder %s of "
                        "%s", device_id, peer, head.encoder_hash[:12], head.run)
            return None
        if bundle.encoder == head.encoder_hash:
            return None
        return (f"bundle refused: the device's encoder {bundle.short} ({bundle.profile} "
                f"bundle) is not encoder {head.encoder_hash[:12]} of {head.run}, which this "
                "server serves")

    def run_batch(self, items: list[np.ndarray]) -> list[Any]:
        batch = np.stack(items)
        actions = (self.head.act_features(batch) if self.mode == "split"
                   else self.head.act_observations(batch))
        return [a if a.ndim else int(a) for a in actions]

    def describe(self) -> dict[str, Any]:
        return {"mode": self.mode, "feature_shape": list(self.head.feature_shape),
                "encoder": self.head.encoder_hash[:12]}

    def summary(self) -> dict[str, Any]:
        p50 = self.preprocess_ms.median()
        return {"preprocess_ms_p50": None if p50 is None else round(p50, 4)}
