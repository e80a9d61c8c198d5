"""``EnvService`` over any Python env that follows :class:`BridgeEnv` (the LIBERO adapter, test fakes).

One client at a time, one live episode: every ``Step`` must name the episode id its ``Reset`` returned, so a
client whose server restarted gets FAILED_PRECONDITION rather than silently stepping a fresh scene. Episode ids
start from the clock, so a restarted server never accepts an id of the previous process.

Every call into the env runs on one dedicated thread (:class:`EnvThread`), whichever gRPC worker received it:
MuJoCo's EGL context is bound to the thread that created it, and a frame rendered on another thread is garbage
(black with noise stripes), silently. The env is built on that thread too when ``serve_env`` gets a factory.

A server binds loopback by default. Off loopback it needs a token (:func:`check_bind`): every call must then
carry ``authorization: Bearer <token>`` metadata, else UNAUTHENTICATED; ``tls=(cert_pem, key_pem)`` serves TLS.
"""

from __future__ import annotations

import hmac
import ipaddress
import queue
import threading
import time
from concurrent import futures
from typing import Any, Callable, Optional, Tuple, Union

import grpc
import numpy as np

from . import PROTOCOL_VERSION
from ._proto import bridge_pb2 as pb
from ._proto import bridge_pb2_grpc as pbg
from .wire import EnvSpec, Info, Obs, ResetOptions, info_to_pb, obs_to_pb, reset_options_from_pb

DEFAULT_ENV_ADDR = "127.0.0.1:50061"
MAX_MESSAGE_BYTES = 16 << 20
TOKEN_HEADER = "authorization"
MAX_TOKEN_BYTES = 4096
GRPC_WORKERS = 4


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


class EnvThread:
    """One thread that owns an env: ``call(f, *args)`` queues ``f`` to it and waits for its result (or exception).

    Whatever thread a gRPC call arrives on, the env only ever runs here, so a graphics context the env creates
    (MuJoCo's EGL) is always current on the thread that uses it.
    """

    def __init__(self, name: str = "routerlt-env"):
        self._q: "queue.Queue[Optional[Tuple[Callable, tuple, futures.Future]]]" = queue.Queue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def ident(self) -> Optional[int]:
        return self._thread.ident

    def _run(self) -> None:
        while True:
            job = self._q.get()
            if job is None:
                return
            f, args, fut = job
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(f(*args))
            except BaseException as e:  # noqa: BLE001 (handed to the caller, which re-raises it)
                fut.set_exception(e)

    def call(self, f: Callable, *args: Any) -> Any:
        if threading.get_ident() == self._thread.ident:
            return f(*args)
        fut: futures.Future = futures.Future()
        self._q.put((f, args, fut))
        return fut.result()

    def stop(self) -> None:
        self._q.put(None)


class EnvServicer(pbg.EnvServiceServicer):
    def __init__(self, env: Union[BridgeEnv, Callable[[], BridgeEnv]], protocol_version: int = PROTOCOL_VERSION):
        self.thread = EnvThread()
        # A factory builds the env on its thread (a LIBERO scene creates its context there).
        self.env: BridgeEnv = env if hasattr(env, "reset") else self.thread.call(env)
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
        server = self.thread.call(self.env.describe)
        return pb.EnvSpecResponse(protocol_version=self.version, spec=self.env.spec.to_pb(), server=server)

    def Reset(self, request, context):
        opts = reset_options_from_pb(request.options)
        with self.lock:
            self.episode = None
            try:
                obs, info = self.thread.call(self.env.reset, int(request.seed), opts)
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
            obs, reward, terminated, truncated, info = self.thread.call(self.env.step, action)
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
            a = self.thread.call(self.env.expert_action)
        if a is None:
            context.abort(grpc.StatusCode.UNIMPLEMENTED, "this env server has no scripted expert")
        return pb.ExpertResponse(action=np.asarray(a, dtype=np.float32).tolist())


class TokenError(ValueError):
    """A token file that cannot serve as a shared secret, or a bind that needs one."""


def read_token(path: str) -> str:
    """The token in ``path`` (surrounding whitespace dropped): printable ASCII without spaces, at most 4 KiB."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_TOKEN_BYTES + 65)
    except OSError as e:
        raise TokenError(f"token file {path}: {e}") from None
    t = raw.strip()
    if not t:
        raise TokenError(f"token file {path}: the token is empty")
    if len(t) > MAX_TOKEN_BYTES or not all(33 <= c < 127 for c in t):
        raise TokenError(f"token file {path}: use at most {MAX_TOKEN_BYTES} printable ASCII bytes without spaces")
    return t.decode("ascii")


def is_loopback(addr: str) -> bool:
    """Whether ``HOST:PORT`` binds only loopback (127.0.0.0/8, ::1, localhost)."""
    host = addr.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(addr: str, token: Optional[str]) -> None:
    if not is_loopback(addr) and not token:
        raise TokenError(
            f"refusing to serve on {addr} without a token: anyone who can reach it could drive the simulator; "
            "bind 127.0.0.1 or [::1], or pass --token-file (and --tls-cert/--tls-key off a trusted network)"
        )


class _TokenCheck(grpc.ServerInterceptor):
    """UNAUTHENTICATED for every call that does not carry ``authorization: Bearer <token>``."""

    def __init__(self, token: str):
        self._want = f"Bearer {token}".encode()

        def refuse(why):
            def abort(_request, context):
                context.abort(grpc.StatusCode.UNAUTHENTICATED, why)
            return grpc.unary_unary_rpc_method_handler(abort)

        self._missing = refuse(f"this server requires a token (metadata `{TOKEN_HEADER}: Bearer <token>`)")
        self._wrong = refuse("the call's token is not this server's")

    def intercept_service(self, continuation, details):
        got = dict(details.invocation_metadata or ()).get(TOKEN_HEADER)
        if got is None:
            return self._missing
        got = got.encode() if isinstance(got, str) else got
        return continuation(details) if hmac.compare_digest(got, self._want) else self._wrong


def make_server(
    servicer_adder, servicer, addr: str, max_message_bytes: int = MAX_MESSAGE_BYTES,
    token: Optional[str] = None, tls: Optional[Tuple[bytes, bytes]] = None,
) -> Tuple[grpc.Server, int]:
    """A started-on-demand gRPC server with bounded messages; returns (server, bound port).

    ``token``: required on every call (and required for a non-loopback ``addr``); ``tls``: (certificate chain
    PEM, private key PEM).
    """
    check_bind(addr, token)
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=GRPC_WORKERS),
        interceptors=[_TokenCheck(token)] if token else [],
        options=[
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
        ],
    )
    servicer_adder(servicer, server)
    if tls is not None:
        cert, key = tls
        port = server.add_secure_port(addr, grpc.ssl_server_credentials([(key, cert)]))
    else:
        port = server.add_insecure_port(addr)
    if port == 0:
        raise OSError(f"cannot bind {addr}")
    return server, port


def serve_env(env: Union[BridgeEnv, Callable[[], BridgeEnv]], addr: str = DEFAULT_ENV_ADDR,
              protocol_version: int = PROTOCOL_VERSION, max_message_bytes: int = MAX_MESSAGE_BYTES,
              token: Optional[str] = None, tls: Optional[Tuple[bytes, bytes]] = None) -> Tuple[grpc.Server, int]:
    """Serve ``env`` (or the env a factory builds, on the env thread) on ``addr``; returns (server, bound port)."""
    check_bind(addr, token)
    server, port = make_server(
        pbg.add_EnvServiceServicer_to_server, EnvServicer(env, protocol_version), addr, max_message_bytes,
        token=token, tls=tls,
    )
    server.start()
    return server, port
