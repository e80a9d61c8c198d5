"""The Python bridge servers against the Rust client (the `routerlt` binary), with a tiny fake env.

Needs: grpcio, protobuf, numpy, pyarrow (the CI venv) and ROUTERLT_BIN. What is checked here:
  * the wire helpers refuse malformed frames/states naming the field;
  * `routerlt demos --env libero:ADDR` records a dataset through EnvService (reset, steps, the Expert RPC);
  * a protocol-version mismatch is refused at the handshake, with both versions in the message;
  * a server SIGKILLed mid-episode gives the Rust client a clear error and no panic.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "python" / "routerlt_bridge"))

from routerlt_bridge import PROTOCOL_VERSION  # noqa: E402
from routerlt_bridge._proto import bridge_pb2 as pb  # noqa: E402
from routerlt_bridge.env_server import BridgeEnv, OptionError, serve_env  # noqa: E402
from routerlt_bridge.libero_env import quat2axisangle  # noqa: E402
from routerlt_bridge.wire import Camera, EnvSpec, Info, Obs, WireError, obs_from_pb, obs_to_pb  # noqa: E402

BIN = os.environ.get("ROUTERLT_BIN")
needs_bin = pytest.mark.skipif(not BIN, reason="ROUTERLT_BIN not set")


class Fake(BridgeEnv):
    """Two 16×16 cameras, 8-D state, a 1-D 'reach' with phases approach → pickup at x ≥ 0.2."""

    def __init__(self, step_delay: float = 0.0, horizon: int = 50):
        self.delay = step_delay
        self.spec = EnvSpec(
            name="fake", action_low=[-1.0] * 7, action_high=[1.0] * 7, proprio_dim=8,
            cameras=[Camera("agentview", 16, 16), Camera("eye_in_hand", 16, 16)],
            phase_names=["approach", "pickup", "transport", "place"], critical_phases=["pickup"],
            control_hz=20.0, max_steps=horizon,
        )
        self.x, self.t = 0.0, 0

    def _obs(self):
        img = np.full((16, 16, 3), int(self.t) % 256, dtype=np.uint8)
        q = np.zeros(8, dtype=np.float32)
        q[0] = self.x
        return Obs(self.t, [("agentview", img), ("eye_in_hand", img)], q, "pick up the butter and place it in the basket")

    def _info(self):
        return Info(privileged_phase=1 if self.x >= 0.2 else 0, state=[self.x])

    def reset(self, seed, options):
        if options.task not in (None, "butter"):
            raise OptionError(f"task {options.task!r}")
        self.x, self.t = 0.0, 0
        return self._obs(), self._info()

    def step(self, action):
        time.sleep(self.delay)
        self.x += 0.05 * float(action[0])
        self.t += 1
        return self._obs(), 0.0, False, self.t >= self.spec.max_steps, self._info()

    def expert_action(self):
        return np.array([1, 0, 0, 0, 0, 0, -1], dtype=np.float32)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demos(addr: str, out: Path, *extra: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [BIN, "demos", "--env", f"libero:{addr}", "--episodes", "1", "--out", str(out), "--quiet", *extra],
        capture_output=True, text=True, timeout=timeout,
    )


def test_wire_refuses_malformed_observations_naming_the_field():
    cams = [Camera("agentview", 4, 2)]
    o = Obs(0, [("agentview", np.zeros((2, 4, 3), np.uint8))], np.zeros(3, np.float32), "x")
    m = obs_to_pb(o)
    assert obs_from_pb(m, cams, 3).images[0][1].shape == (2, 4, 3)
    bad = pb.Observation()
    bad.CopyFrom(m)
    bad.images[0].data = bad.images[0].data[:-1]
    with pytest.raises(WireError, match="has 23 bytes"):
        obs_from_pb(bad, cams, 3)
    with pytest.raises(WireError, match="proprio has 3 values"):
        obs_from_pb(m, cams, 8)
    with pytest.raises(WireError, match="expected 'wrist'"):
        obs_from_pb(m, [Camera("wrist", 4, 2)], 3)


def test_quat2axisangle_matches_a_known_rotation():
    # 90° about z: (x, y, z, w) = (0, 0, sin 45°, cos 45°).
    s = np.sqrt(0.5)
    np.testing.assert_allclose(quat2axisangle(np.array([0, 0, s, s])), [0, 0, np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(quat2axisangle(np.array([0, 0, 0, 1.0])), [0, 0, 0])


@needs_bin
def test_rust_client_records_demos_from_a_python_env_server(tmp_path):
    pa = pytest.importorskip("pyarrow.parquet")
    server, port = serve_env(Fake(horizon=12), f"127.0.0.1:{free_port()}")
    try:
        r = demos(f"127.0.0.1:{port}", tmp_path / "d", "--item", "butter")
        assert r.returncode == 0, r.stderr
        t = pa.read_table(tmp_path / "d" / "data" / "chunk-000" / "file-000.parquet").to_pydict()
        assert len(t["frame_index"]) == 12
        phase_col = next(k for k in t if "phase" in k)
        assert t[phase_col][0] == 0 and t[phase_col][-1] == 1, t[phase_col]
        r = demos(f"127.0.0.1:{port}", tmp_path / "e", "--item", "a unicorn")
        assert r.returncode != 0 and "bad reset option" in r.stderr and "panicked" not in r.stderr, r.stderr
    finally:
        server.stop(0)


@needs_bin
def test_protocol_version_mismatch_is_refused_at_the_handshake(tmp_path):
    server, port = serve_env(Fake(), f"127.0.0.1:{free_port()}", protocol_version=PROTOCOL_VERSION + 1)
    try:
        r = demos(f"127.0.0.1:{port}", tmp_path / "d")
        assert r.returncode != 0
        assert "handshake" in r.stderr and f"v{PROTOCOL_VERSION}" in r.stderr, r.stderr
        assert "panicked" not in r.stderr
        assert not (tmp_path / "d" / "data").exists()
    finally:
        server.stop(0)


def _serve_fake_forever(port: int) -> None:
    server, _ = serve_env(Fake(step_delay=0.02, horizon=100000), f"127.0.0.1:{port}")
    print("listening", flush=True)
    server.wait_for_termination()


@needs_bin
def test_a_server_killed_mid_episode_is_a_clear_error_without_panic(tmp_path):
    port = free_port()
    srv = subprocess.Popen([sys.executable, __file__, "serve", str(port)], stdout=subprocess.PIPE, text=True)
    try:
        assert srv.stdout.readline().strip() == "listening"
        client = subprocess.Popen(
            [BIN, "demos", "--env", f"libero:127.0.0.1:{port}", "--episodes", "1", "--out", str(tmp_path / "d"),
             "--quiet"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        time.sleep(1.5)  # reset + a few dozen steps at 20 ms each
        assert client.poll() is None, client.communicate()
        srv.send_signal(signal.SIGKILL)
        _, err = client.communicate(timeout=60)
        assert client.returncode == 1, err
        assert "episode is lost" in err and "127.0.0.1" in err, err
        assert "panicked" not in err
    finally:
        srv.kill()



def test_committed_stubs_match_the_proto(tmp_path):
    pytest.importorskip("grpc_tools")
    from routerlt_bridge import regen  # noqa: PLC0415

    regen.generate(tmp_path)
    pkg = ROOT / "python" / "routerlt_bridge" / "routerlt_bridge" / "_proto"
    for f in ("bridge_pb2.py", "bridge_pb2_grpc.py"):
        fresh = (tmp_path / "routerlt" / "v1" / f).read_text()
        assert (pkg / f).read_text() == fresh, f"{f} is stale: run python -m routerlt_bridge.regen"


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "serve":
    _serve_fake_forever(int(sys.argv[2]))
