"""LeRobot SmolVLA behind ``GeneralistService``, loaded from a local checkpoint directory (no hub access).

* ``Encode`` runs the prefix pass only — SigLIP image tokens per camera, language tokens, the state token, through
  the (truncated) SmolVLM text stack — and returns the VLM's final-normed prefix hidden states at the valid
  (non-padding) positions: the natural input of an RL-token encoder. The KV cache of that pass is kept under a
  cache key.
* ``Propose`` runs the flow-matching action expert (``num_steps`` Euler steps from t = 1 to 0, as LeRobot's
  ``sample_actions``) on the cached prefix when the request names its key — one prefix pass serves a router
  decision and a refill — and returns the denoised, unnormalized H × d_a chunk.

Observations arrive as uint8 HWC frames named by the bridge (``agentview``, ``eye_in_hand``); ``--cameras`` maps
them to the policy's image features. Frames become float CHW in [0, 1] and go through the checkpoint's own
pre-processor (tokenizer, normalization) and post-processor (unnormalization), exactly as ``lerobot-eval`` does.
The VLM backbone's config and processor are resolved from ``config.vlm_model_name``, which must be a local
directory or already in the Hugging Face cache (``HF_HUB_OFFLINE=1`` is set).
"""

from __future__ import annotations

import os
import threading
from typing import Dict, List, Optional, Tuple

import grpc
import numpy as np

from . import PROTOCOL_VERSION
from ._proto import bridge_pb2 as pb
from ._proto import bridge_pb2_grpc as pbg
from .env_server import MAX_MESSAGE_BYTES, make_server
from .wire import Camera, WireError, obs_from_pb


def parse_camera_map(s: str) -> List[Tuple[str, str]]:
    """``agentview=observation.images.image,eye_in_hand=observation.images.image2`` → [(bridge, feature)]."""
    out = []
    for part in filter(None, (p.strip() for p in s.split(","))):
        if "=" not in part:
            raise ValueError(f"--cameras entry {part!r} is not NAME=FEATURE")
        a, b = part.split("=", 1)
        out.append((a.strip(), b.strip()))
    if not out:
        raise ValueError("--cameras is empty")
    return out


class SmolVLAGeneralist:
    """The policy plus its processors; ``encode``/``propose`` on one observation at a time (batch 1)."""

    def __init__(self, policy, preprocessor, postprocessor, cameras: List[Tuple[str, str]], image_size: int,
                 device: str = "cpu"):
        import torch  # noqa: PLC0415

        self.torch = torch
        self.policy = policy.to(device).eval()
        self.pre, self.post = preprocessor, postprocessor
        self.device = device
        cfg = policy.config
        feats = list(cfg.image_features)
        missing = [f for _, f in cameras if f not in feats]
        if missing:
            raise ValueError(f"--cameras names {missing}, the policy's image features are {feats}")
        self.camera_map = cameras
        self.cameras = [Camera(name, image_size, image_size) for name, _ in cameras]
        self.state_dim = int(cfg.robot_state_feature.shape[0])
        self.action_dim = int(cfg.action_feature.shape[0])
        self.horizon = int(cfg.chunk_size)
        self.prefix_dim = int(policy.model.vlm_with_expert.config.text_config.hidden_size)
        # Upper bound on L: image tokens (+ special tokens) per camera, the language budget, the state token.
        self.max_prefix_len = len(cameras) * 600 + int(cfg.tokenizer_max_length) + 1
        self.generator = torch.Generator(device="cpu").manual_seed(0)
        self.cache: Dict[int, tuple] = {}
        self.next_key = 1

    def reset(self, seed: int) -> None:
        self.generator.manual_seed(int(seed) % (2**63))
        self.cache.clear()

    def _batch(self, obs) -> dict:
        torch = self.torch
        batch = {}
        for (name, feature), (_, img) in zip(self.camera_map, obs.images):
            t = torch.from_numpy(np.array(img, dtype=np.uint8)).permute(2, 0, 1).float().div(255.0)
            batch[feature] = t.unsqueeze(0)
        batch["observation.state"] = torch.from_numpy(np.asarray(obs.proprio, dtype=np.float32)).unsqueeze(0)
        batch["task"] = [obs.instruction]
        return self.pre(batch)

    def _prefix(self, obs):
        """One prefix pass: (prefix tokens [L, d] as float32 numpy, prefix pad mask, KV cache)."""
        torch = self.torch
        from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks  # noqa: PLC0415
        from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS  # noqa: PLC0415

        p, m = self.policy, self.policy.model
        with torch.no_grad():
            batch = p._prepare_batch(self._batch(obs))
            images, img_masks = p.prepare_images(batch)
            state = p.prepare_state(batch)
            embs, pad, att = m.embed_prefix(images, img_masks, batch[OBS_LANGUAGE_TOKENS],
                                            batch[OBS_LANGUAGE_ATTENTION_MASK], state=state)
            att2d = make_att_2d_masks(pad, att)
            pos = torch.cumsum(pad, dim=1) - 1
            outs, kv = m.vlm_with_expert.forward(attention_mask=att2d, position_ids=pos, past_key_values=None,
                                                 inputs_embeds=[embs, None], use_cache=True, fill_kv_cache=True)
            hidden = outs[0][0][pad[0]].to(torch.float32).cpu().numpy()
        return hidden, pad, kv

    def encode(self, obs) -> Tuple[np.ndarray, int]:
        hidden, pad, kv = self._prefix(obs)
        key = self.next_key
        self.next_key += 1
        self.cache = {key: (pad, kv)}  # one cached pass: the runtime's decision-then-refill
        return hidden, key

    def propose(self, obs, key: int) -> Tuple[np.ndarray, Optional[np.ndarray], bool]:
        torch = self.torch
        hit = self.cache.pop(key, None)
        hidden = None
        if hit is None:
            hidden, pad, kv = self._prefix(obs)
        else:
            pad, kv = hit
        m, cfg = self.policy.model, self.policy.config
        with torch.no_grad():
            x = torch.randn((1, cfg.chunk_size, cfg.max_action_dim), generator=self.generator).to(self.device)
            dt = -1.0 / cfg.num_steps
            for k in range(cfg.num_steps):
                t = torch.tensor(1.0 + k * dt, dtype=torch.float32, device=self.device).expand(1)
                x = x + dt * m.denoise_step(pad, kv, x, t)
            actions = x[:, :, : self.action_dim]
            if cfg.adapt_to_pi_aloha:
                actions = self.policy._pi_aloha_encode_actions(actions)
            actions = self.post(actions)
        return np.asarray(actions[0].to(torch.float32).cpu().numpy(), dtype=np.float32), hidden, hit is not None


def load_smolvla(checkpoint: str, cameras: str, image_size: int, device: str = "cpu") -> SmolVLAGeneralist:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.policies.factory import make_pre_post_processors  # noqa: PLC0415
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy  # noqa: PLC0415

    policy = SmolVLAPolicy.from_pretrained(checkpoint, local_files_only=True)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=checkpoint)
    return SmolVLAGeneralist(policy, pre, post, parse_camera_map(cameras), image_size, device)


def _prefix_pb(hidden: np.ndarray) -> pb.PrefixTokens:
    return pb.PrefixTokens(len=hidden.shape[0], dim=hidden.shape[1], data=hidden.reshape(-1).tolist())


class GeneralistServicer(pbg.GeneralistServiceServicer):
    def __init__(self, g: SmolVLAGeneralist, protocol_version: int = PROTOCOL_VERSION, name: str = "smolvla"):
        self.g, self.version, self.name = g, protocol_version, name
        self.lock = threading.Lock()

    def _spec(self) -> pb.GeneralistSpec:
        g = self.g
        return pb.GeneralistSpec(
            name=self.name, horizon=g.horizon, action_dim=g.action_dim, prefix_dim=g.prefix_dim,
            max_prefix_len=g.max_prefix_len, state_dim=g.state_dim,
            cameras=[pb.CameraSpec(name=c.name, width=c.width, height=c.height) for c in g.cameras],
        )

    def Spec(self, request, context):
        if request.protocol_version != self.version:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                          f"client speaks routerlt bridge protocol v{request.protocol_version}, this server speaks v{self.version}")
        return pb.GeneralistSpecResponse(protocol_version=self.version, spec=self._spec(), server=f"routerlt_bridge {self.name}")

    def _obs(self, m, context):
        try:
            return obs_from_pb(m, self.g.cameras, self.g.state_dim)
        except WireError as e:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))

    def Reset(self, request, context):
        with self.lock:
            self.g.reset(request.seed)
        return pb.GeneralistResetResponse()

    def Encode(self, request, context):
        obs = self._obs(request.observation, context)
        with self.lock:
            hidden, key = self.g.encode(obs)
        return pb.EncodeResponse(prefix=_prefix_pb(hidden), cache_key=key)

    def Propose(self, request, context):
        obs = self._obs(request.observation, context)
        with self.lock:
            actions, hidden, reused = self.g.propose(obs, request.cache_key)
            if request.return_prefix and hidden is None:
                hidden, _ = self.g.encode(obs)
        if not np.all(np.isfinite(actions)):
            context.abort(grpc.StatusCode.INTERNAL, "the policy produced a non-finite chunk")
        r = pb.ProposeResponse(horizon=actions.shape[0], action_dim=actions.shape[1],
                               actions=actions.reshape(-1).tolist(), prefix_reused=reused)
        if request.return_prefix:
            r.prefix.CopyFrom(_prefix_pb(hidden))
        return r


def serve_generalist(g: SmolVLAGeneralist, addr: str, protocol_version: int = PROTOCOL_VERSION,
                     max_message_bytes: int = MAX_MESSAGE_BYTES, token=None, tls=None):
    server, port = make_server(pbg.add_GeneralistServiceServicer_to_server, GeneralistServicer(g, protocol_version),
                               addr, max_message_bytes, token=token, tls=tls)
    server.start()
    return server, port


def serve_smolvla(checkpoint: str, addr: str, cameras: str, image_size: int, device: str = "cpu",
                  token=None, tls=None):
    g = load_smolvla(checkpoint, cameras, image_size, device)
    server, port = serve_generalist(g, addr, token=token, tls=tls)
    return server, port, f"SmolVLA from {checkpoint} ({g.horizon}x{g.action_dim} chunks, prefix width {g.prefix_dim})"
