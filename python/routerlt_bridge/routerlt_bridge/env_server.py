"""``EnvService`` over any Python env that follows :class:`BridgeEnv` (the LIBERO adapter, test fakes).

One client at a time, one live episode: every ``Step`` must name the episode id its ``Reset`` returned, so a
client whose server restarted gets FAILED_PRECONDITION rather than silently stepping a fresh scene. Episode ids
start from the clock, so a restarted server never accepts an id of the previous process.
"""

from __future__ import annotations

import threading
import time
from concurrent import futures
from typing import Optional, Tuple

import grpc
import numpy as np

from . import PROTOCOL_VERSION
from ._proto import bridge_pb2 as pb
from ._proto import bridge_pb2_grpc as pbg
from .wire import EnvSpec, Info, Obs, ResetOptions, info_to_pb, obs_to_pb, reset_options_from_pb

DEFAULT_ENV_ADDR = "127.0.0.1:50061"
MAX_MESSAGE_BYTES = 16 << 20


class OptionError(ValueError):
    """A reset option the env does not understand (answered with INVALID_ARGUMENT)."""


class BridgeEnv:
    """What the server needs of an env. ``step`` receives the action already checked for length/finiteness."""

    spec: EnvSpec

    def reset(self, seed: int, options: ResetOptions) -> Tuple[Obs, Info]:
        raise NotImplementedError

    def step(self, action: np.ndarray) -> Tuple[Obs, float, bool, bool, Info]:
        raise NotImplementedError

    def expert_action(self) -> Optional[np.ndarray]:
        """The scripted expert's action for the current state, or None when the env has none."""
        return None

    def describe(self) -> str:
        return type(self).__name__


class EnvServicer(pbg.EnvServiceServicer):
    def __init__(self, env: BridgeEnv, protocol_version: int = PROTOCOL_VERSION):
        self.env = env
        self.version = protocol_version
        self.lock = threading.Lock()
        self.episode: Optional[int] = None
        self.next_id = time.time_ns() | 1

    def Spec(self, request, context):
        if request.protocol_version != self.version:
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"client speaks routerlt bridge protocol v{request.protocol_version}, this server speaks v{self.version}",
            )
        return pb.EnvSpecResponse(protocol_version=self.version, spec=self.env.spec.to_pb(), server=self.env.describe())

    def Reset(self, request, context):
        opts = reset_options_from_pb(request.options)
        with self.lock:
            self.episode = None
            try:
                obs, info = self.env.reset(int(request.seed), opts)
            except OptionError as e:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"bad reset option: {e}")
            eid = self.next_id
            self.next_id += 2
            self.episode = eid
            return pb.ResetResponse(observation=obs_to_pb(obs), info=info_to_pb(info), episode_id=eid)

    def _check_episode(self, eid: int, context) -> None:
        if self.episode != eid:
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"episode {eid} is not running on this server (it ended, or the server restarted); reset first",
            )

    def Step(self, request, context):
        spec = self.env.spec
        action = np.asarray(request.action, dtype=np.float64)
        if action.shape != (spec.action_dim,):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"action has {action.size} components, the env expects {spec.action_dim}")
        if not np.all(np.isfinite(action)):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"action component {int(np.argmin(np.isfinite(action)))} is not finite")
        with self.lock:
            self._check_episode(request.episode_id, context)
            obs, reward, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                self.episode = None
            return pb.StepResponse(
                observation=obs_to_pb(obs),
                reward=float(reward),
                terminated=bool(terminated),
                truncated=bool(truncated),
                info=info_to_pb(info),
            )

    def Expert(self, request, context):
        with self.lock:
            self._check_episode(request.episode_id, context)
            a = self.env.expert_action()
        if a is None:
            context.abort(grpc.StatusCode.UNIMPLEMENTED, "this env server has no scripted expert")
        return pb.ExpertResponse(action=np.asarray(a, dtype=np.float32).tolist())


def make_server(
    servicer_adder, servicer, addr: str, max_message_bytes: int = MAX_MESSAGE_BYTES
) -> Tuple[grpc.Server, int]:
    """A started-on-demand gRPC server with bounded messages; returns (server, bound port)."""
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=2),
        options=[
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
        ],
    )
    servicer_adder(servicer, server)
    port = server.add_insecure_port(addr)
    if port == 0:
        raise OSError(f"cannot bind {addr}")
    return server, port


def serve_env(env: BridgeEnv, addr: str = DEFAULT_ENV_ADDR, protocol_version: int = PROTOCOL_VERSION,
              max_message_bytes: int = MAX_MESSAGE_BYTES) -> Tuple[grpc.Server, int]:
    server, port = make_server(
        pbg.add_EnvServiceServicer_to_server, EnvServicer(env, protocol_version), addr, max_message_bytes
    )
    server.start()
    return server, port
