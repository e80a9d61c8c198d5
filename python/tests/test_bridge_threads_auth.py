"""The Python env server's env thread, token and TLS (issue 23, items 1 and 3), with fake envs on loopback.

* Every env call runs on the thread that created the env's "context": ``GlFake`` stands in for MuJoCo's EGL
  context, which renders garbage on any other thread; frames served from concurrent calls must equal direct
  renders of the same states.
* A server with a token answers UNAUTHENTICATED without it or with another one and serves the right one; the
  Rust client takes it from ``--token-file`` or ``$ROUTERLT_BRIDGE_TOKEN``; a non-loopback bind without a token
  is refused; TLS serves a client that trusts the certificate (generated here with ``openssl``).
* ``--image-size`` that the server does not render is refused with ``--env``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "python" / "routerlt_bridge"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from routerlt_bridge import PROTOCOL_VERSION  # noqa: E402
from routerlt_bridge._proto import bridge_pb2 as pb  # noqa: E402
from routerlt_bridge._proto import bridge_pb2_grpc as pbg  # noqa: E402
from routerlt_bridge.env_server import BridgeEnv, TokenError, serve_env  # noqa: E402
from routerlt_bridge.wire import Camera, EnvSpec, Info, Obs  # noqa: E402
from test_bridge import Fake, free_port  # noqa: E402

BIN = os.environ.get("ROUTERLT_BIN")
needs_bin = pytest.mark.skipif(not BIN, reason="ROUTERLT_BIN not set")


class GlFake(BridgeEnv):
    """A scene whose render context is bound to the thread that created it (at the first reset, as LIBERO's
    ``OffScreenRenderEnv`` is): rendered on another thread, a frame is noise stripes, as EGL's are."""

    def __init__(self):
        self.spec = EnvSpec(
            name="glfake", action_low=[-1.0] * 7, action_high=[1.0] * 7, proprio_dim=8,
            cameras=[Camera("agentview", 16, 16), Camera("eye_in_hand", 16, 16)],
            phase_names=["approach", "pickup"], critical_phases=["pickup"], control_hz=20.0, max_steps=50,
        )
        self.context_thread = None
        self.wrong_thread_renders = 0
        self.x, self.t = 0.0, 0

    def _render(self):
        if threading.get_ident() != self.context_thread:
            self.wrong_thread_renders += 1
            img = np.zeros((16, 16, 3), np.uint8)
            img[::3] = np.random.default_rng().integers(0, 255, (6, 16, 3), dtype=np.uint8)
            return img
        v = np.uint8(int(self.x * 1000) % 256)
        img = np.full((16, 16, 3), v, np.uint8)
        img[:, :, 1] = np.uint8(self.t % 256)
        return img

    def _obs(self):
        img = self._render()
        return Obs(self.t, [("agentview", img), ("eye_in_hand", img[::-1].copy())], np.zeros(8, np.float32), "x")

    def reset(self, seed, options):
        if self.context_thread is None:
            self.context_thread = threading.get_ident()
        self.x, self.t = (seed % 97) / 97.0, 0
        return self._obs(), Info(privileged_phase=0)

    def step(self, action):
        self.x += 0.01 * float(action[0])
        self.t += 1
        return self._obs(), 0.0, False, False, Info(privileged_phase=0)


def frames(o: pb.Observation):
    return [np.frombuffer(i.data, np.uint8).reshape(i.height, i.width, i.channels) for i in o.images]


def stub(port: int, creds=None):
    target = f"127.0.0.1:{port}"
    ch = grpc.secure_channel(target, creds) if creds else grpc.insecure_channel(target)
    return ch, pbg.EnvServiceStub(ch)


def test_every_frame_served_from_concurrent_calls_equals_a_direct_render():
    env = GlFake()
    server, port = serve_env(env, f"127.0.0.1:{free_port()}")
    ch, s = stub(port)
    try:
        seeds = list(range(24))

        def reset(seed):
            r = s.Reset(pb.ResetRequest(seed=seed))
            return seed, frames(r.observation)

        with ThreadPoolExecutor(8) as pool:
            served = list(pool.map(reset, seeds))
        # Then an episode stepped while other calls (Spec) arrive on the other workers.
        r = s.Reset(pb.ResetRequest(seed=5))
        with ThreadPoolExecutor(4) as pool:
            specs = [pool.submit(s.Spec, pb.SpecRequest(protocol_version=PROTOCOL_VERSION)) for _ in range(16)]
            steps = [frames(s.Step(pb.StepRequest(episode_id=r.episode_id, action=[0.5] + [0.0] * 6)).observation)
                     for _ in range(10)]
            for f in specs:
                f.result()
    finally:
        server.stop(0)
        ch.close()
    assert env.wrong_thread_renders == 0
    direct = GlFake()  # its context is this thread's
    for seed, got in served:
        want = [img for _, img in direct.reset(seed, None)[0].images]
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w, err_msg=f"seed {seed}")
    direct.reset(5, None)
    for t, got in enumerate(steps):
        want = [img for _, img in direct.step(np.array([0.5] + [0.0] * 6))[0].images]
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w, err_msg=f"step {t}")


def test_a_factory_builds_the_env_on_the_env_thread():
    built = {}

    def make():
        built["thread"] = threading.get_ident()
        return GlFake()

    server, port = serve_env(make, f"127.0.0.1:{free_port()}")
    ch, s = stub(port)
    try:
        s.Reset(pb.ResetRequest(seed=1))
    finally:
        server.stop(0)
        ch.close()
    assert built["thread"] != threading.get_ident()


def _call(s, metadata):
    return s.Spec(pb.SpecRequest(protocol_version=PROTOCOL_VERSION), metadata=metadata)


def test_a_server_with_a_token_refuses_no_token_and_a_wrong_one_and_serves_the_right_one():
    server, port = serve_env(Fake(), f"127.0.0.1:{free_port()}", token="right-token")
    ch, s = stub(port)
    try:
        for md, why in [(None, "requires a token"), ((("authorization", "Bearer wrong"),), "not this server's")]:
            with pytest.raises(grpc.RpcError) as e:
                _call(s, md)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED and why in e.value.details()
        assert _call(s, (("authorization", "Bearer right-token"),)).spec.name == "fake"
        # Every call is checked, not only the handshake.
        with pytest.raises(grpc.RpcError) as e:
            s.Reset(pb.ResetRequest(seed=1))
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    finally:
        server.stop(0)
        ch.close()


def test_a_non_loopback_bind_without_a_token_is_refused(tmp_path):
    with pytest.raises(TokenError, match="without a token"):
        serve_env(Fake(), "0.0.0.0:0")
    r = subprocess.run([sys.executable, "-m", "routerlt_bridge", "libero", "--addr", "0.0.0.0:0"],
                       cwd=ROOT / "python" / "routerlt_bridge", capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--token-file" in r.stderr, r.stderr
    empty = tmp_path / "empty"
    empty.write_text("\n")
    r = subprocess.run([sys.executable, "-m", "routerlt_bridge", "libero", "--token-file", str(empty)],
                       cwd=ROOT / "python" / "routerlt_bridge", capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and str(empty) in r.stderr and "empty" in r.stderr, r.stderr


def _demos(port, out, *extra, env=None):
    return subprocess.run(
        [BIN, "demos", "--env", f"libero:127.0.0.1:{port}", "--episodes", "1", "--out", str(out), "--quiet",
         "--max-steps", "3", *extra],
        capture_output=True, text=True, timeout=60, env={**os.environ, **(env or {})},
    )


@needs_bin
def test_the_rust_client_reads_the_token_from_a_file_or_the_environment(tmp_path):
    server, port = serve_env(Fake(), f"127.0.0.1:{free_port()}", token="s3cret")
    tok = tmp_path / "token"
    tok.write_text("s3cret\n")
    bad = tmp_path / "bad"
    bad.write_text("nope\n")
    clean = {"ROUTERLT_BRIDGE_TOKEN": ""}
    try:
        r = _demos(port, tmp_path / "none", env=clean)
        assert r.returncode != 0, r.stderr  # an empty variable is refused before dialling
        r = subprocess.run([BIN, "demos", "--env", f"libero:127.0.0.1:{port}", "--episodes", "1", "--out",
                            str(tmp_path / "unset"), "--quiet"], capture_output=True, text=True, timeout=60,
                           env={k: v for k, v in os.environ.items() if k != "ROUTERLT_BRIDGE_TOKEN"})
        assert r.returncode == 1 and "authentication" in r.stderr and "panicked" not in r.stderr, r.stderr
        r = _demos(port, tmp_path / "wrong", "--token-file", str(bad))
        assert r.returncode == 1 and "not this server's" in r.stderr, r.stderr
        r = _demos(port, tmp_path / "file", "--token-file", str(tok))
        assert r.returncode == 0, r.stderr
        r = _demos(port, tmp_path / "var", env={"ROUTERLT_BRIDGE_TOKEN": "s3cret"})
        assert r.returncode == 0, r.stderr
    finally:
        server.stop(0)


def _self_signed(tmp_path):
    if not shutil.which("openssl"):
        pytest.skip("openssl not installed (generates the test's self-signed certificate)")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost",
                    # An end-entity certificate: rustls refuses a CA certificate presented as the server's own.
                    "-addext", "basicConstraints=critical,CA:FALSE", "-keyout", str(key), "-out", str(cert)],
                   check=True, capture_output=True, timeout=60)
    return cert, key


def test_tls_serves_a_client_that_trusts_the_certificate(tmp_path):
    cert, key = _self_signed(tmp_path)
    tls = (cert.read_bytes(), key.read_bytes())
    server, port = serve_env(Fake(), f"127.0.0.1:{free_port()}", token="t", tls=tls)
    ch, s = stub(port, grpc.ssl_channel_credentials(root_certificates=tls[0]))
    try:
        assert _call(s, (("authorization", "Bearer t"),)).spec.name == "fake"
        if BIN:
            tok = tmp_path / "token"
            tok.write_text("t")
            r = _demos(port, tmp_path / "d", "--token-file", str(tok), "--tls-ca", str(cert))
            assert r.returncode == 0, r.stderr
            r = _demos(port, tmp_path / "plain", "--token-file", str(tok))
            assert r.returncode == 1 and "panicked" not in r.stderr, r.stderr
    finally:
        server.stop(0)
        ch.close()


@needs_bin
def test_an_image_size_the_server_does_not_render_is_refused_with_env(tmp_path):
    server, port = serve_env(Fake(), f"127.0.0.1:{free_port()}")
    try:
        r = _demos(port, tmp_path / "d", "--image-size", "32")
        assert r.returncode == 2 and "--image-size 32" in r.stderr and "16" in r.stderr, r.stderr
        assert not (tmp_path / "d").exists()
        r = _demos(port, tmp_path / "e", "--image-size", "16")
        assert r.returncode == 0, r.stderr
    finally:
        server.stop(0)
