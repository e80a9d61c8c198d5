"""``python -m routerlt_bridge.ray serve|reproduce``: routerlt's env servers and reproduce seeds on a Ray cluster.

``serve`` starts ``--replicas`` env servers as Ray actors (one CPU each, spread over the nodes), each actor running
one server process bound to ``--bind`` (loopback by default) on a free port. Every server is checked with a
``Spec`` call before its endpoint is listed; the endpoints file (one ``HOST:PORT`` a line, ``#`` comments) is what
``routerlt eval --env libero:@FILE`` reads. A replica whose actor or server process dies is restarted and the file
rewritten (atomically: a reader never sees half a file). SIGINT/SIGTERM stop every replica.

``reproduce`` runs ``routerlt reproduce --only-seed s`` for every seed as one Ray task on the shared run directory,
then the aggregating ``routerlt reproduce`` (every seed cached), which writes the combined report.

Ray is optional (``pip install "routerlt-bridge[ray]"``): this module imports without it, and the commands say
how to install it. On a multi-node cluster every node needs grpcio/protobuf (and LIBERO for ``--env libero``),
``--routerlt`` and ``--token-file`` at the same path, and ``reproduce``'s ``--run`` on a shared filesystem; this
package itself is shipped to the nodes by Ray (``py_modules``).
"""

from __future__ import annotations

import argparse
import collections
import ipaddress
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

EMBEDDED_TASKS = ("pick-place", "cable-insertion")
ENV_CHOICES = tuple(f"embedded:{t}" for t in EMBEDDED_TASKS) + ("libero",)
RAY_HINT = 'Ray is not installed: pip install "routerlt-bridge[ray]" (or pip install ray==2.60.0)'
# How long a server may take to print its address and answer Spec: a LIBERO scene builds MuJoCo and loads its
# assets before it binds (tens of seconds on a loaded core).
DEFAULT_START_TIMEOUT = 180.0
OUTPUT_TAIL_LINES = 40
PYTHON_PLACEHOLDER = "{python}"


class LaunchError(RuntimeError):
    """A replica or seed that could not be started or failed; the message names it."""


def _import_ray():
    try:
        import ray  # noqa: PLC0415 (optional extra: imported only when a command needs it)
    except ImportError:
        raise LaunchError(RAY_HINT) from None
    return ray


# ----------------------------------------------------------------------------------------------------------------
# Addresses


def host_port(host: str, port: int) -> str:
    """``HOST:PORT`` as routerlt and gRPC spell it (an IPv6 host in brackets)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def check_bind_host(host: str, token_file: Optional[str]) -> None:
    """Refuse what ``routerlt serve env --addr`` would refuse, before any replica starts: an IP literal (no names:
    the Rust server parses IP:PORT), and off loopback only with a token file."""
    try:
        ip = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        raise LaunchError(f"--bind {host!r}: expected an IP address (127.0.0.1, ::1, 0.0.0.0)") from None
    if not ip.is_loopback and not token_file:
        raise LaunchError(
            f"--bind {host}: not a loopback address, so anyone who reaches it could drive the simulator; give "
            "--token-file (a shared secret every call must carry), or bind 127.0.0.1 / ::1"
        )


# ----------------------------------------------------------------------------------------------------------------
# serve: one replica = one actor = one server process


def server_command(env: str, bind: str, routerlt: str, token_file: Optional[str], image_size: Optional[int],
                   python: str) -> List[str]:
    """The server process a replica runs, bound to port 0 (the server picks a free one and prints it)."""
    addr = host_port(bind.strip("[]"), 0)
    if env == "libero":
        cmd = [python, "-m", "routerlt_bridge", "libero", "--addr", addr]
    else:
        cmd = [routerlt, "serve", "env", "--task", env.split(":", 1)[1], "--addr", addr]
    if token_file:
        cmd += ["--token-file", token_file]
    if image_size is not None:
        cmd += ["--image-size", str(image_size)]
    return cmd


# `routerlt serve env: pick-place on 127.0.0.1:41234[, TLS][, token required]` and
# `routerlt_bridge libero: listening on port 41234 (...)`: the line each server prints once it is bound.
_RUST_BOUND = re.compile(r"^routerlt serve env: \S+ on (\S+?)(?:,|$)")
_PY_BOUND = re.compile(r"^routerlt_bridge \w+: listening on port (\d+)\b")


def bound_port(line: str) -> Optional[int]:
    """The port in a server's start line, or None for any other line."""
    m = _RUST_BOUND.match(line.strip())
    if m:
        return int(m.group(1).rsplit(":", 1)[1])
    m = _PY_BOUND.match(line.strip())
    return int(m.group(1)) if m else None


def spec_check(endpoint: str, token: Optional[str], timeout: float) -> str:
    """A ``Spec`` call on ``endpoint``; returns the server's description. Raises LaunchError naming it."""
    import grpc  # noqa: PLC0415

    from . import PROTOCOL_VERSION  # noqa: PLC0415
    from ._proto import bridge_pb2 as pb  # noqa: PLC0415
    from ._proto import bridge_pb2_grpc as pbg  # noqa: PLC0415

    meta = [("authorization", f"Bearer {token}")] if token else None
    with grpc.insecure_channel(endpoint) as ch:
        try:
            grpc.channel_ready_future(ch).result(timeout=timeout)
            r = pbg.EnvServiceStub(ch).Spec(pb.SpecRequest(protocol_version=PROTOCOL_VERSION), metadata=meta,
                                            timeout=timeout)
        except grpc.FutureTimeoutError:
            raise LaunchError(f"{endpoint}: no gRPC connection within {timeout:.0f} s") from None
        except grpc.RpcError as e:
            raise LaunchError(f"{endpoint}: Spec failed: {e.code().name}: {e.details()}") from None
    return f"{r.server} ({r.spec.name}, {len(r.spec.cameras)} cameras, action {r.spec.action_dim}-D)"


def _die_with_parent() -> None:
    """In the server's child process: get SIGTERM when the actor's worker dies, so that a crashed or killed actor
    never leaves a server bound (and listed nowhere) behind."""
    try:
        import ctypes  # noqa: PLC0415

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass  # not Linux: the actor's stop() still ends the server


class ServerReplica:
    """The body of one replica actor: starts its server, reports whether it still runs, stops it.

    A plain class, wrapped with ``ray.remote`` at launch, so that this module imports without Ray.
    """

    def __init__(self, index: int, cmd: List[str], bind: str, token_file: Optional[str], start_timeout: float):
        self.index, self.cmd, self.bind = index, list(cmd), bind.strip("[]")
        self.token_file, self.start_timeout = token_file, start_timeout
        self.proc: Optional[subprocess.Popen] = None
        self.tail: "collections.deque[str]" = collections.deque(maxlen=OUTPUT_TAIL_LINES)

    def _advertised_host(self) -> str:
        # A wildcard bind is reached at the node's address; any other bind at itself.
        if ipaddress.ip_address(self.bind).is_unspecified:
            import ray  # noqa: PLC0415

            return ray.util.get_node_ip_address()
        return self.bind

    def start(self) -> Dict[str, object]:
        """Launch the server, read its port back, check it with Spec; returns endpoint, pid, node, description."""
        import routerlt_bridge  # noqa: PLC0415

        from .env_server import read_token  # noqa: PLC0415

        env = dict(os.environ)
        # The LIBERO server is `python -m routerlt_bridge`: give it the copy of the package this actor runs
        # (Ray's py_modules, or the source tree), and a headless GL unless the node chose one.
        pkg_parent = str(Path(routerlt_bridge.__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join([pkg_parent] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        env.setdefault("MUJOCO_GL", "egl")
        token = read_token(self.token_file) if self.token_file else None
        self.cmd = [sys.executable if c == PYTHON_PLACEHOLDER else c for c in self.cmd]
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     bufsize=1, env=env, preexec_fn=_die_with_parent)
        port_box: List[int] = []
        bound = threading.Event()

        # The reader keeps draining the server's output for its whole life (a full pipe would block it) and keeps
        # the last lines for the launcher's log when it dies.
        def read(out=self.proc.stdout):
            for line in out:
                self.tail.append(line.rstrip("\n"))
                if not bound.is_set():
                    p = bound_port(line)
                    if p is not None:
                        port_box.append(p)
                        bound.set()
            bound.set()

        threading.Thread(target=read, name=f"replica-{self.index}-output", daemon=True).start()
        deadline = time.monotonic() + self.start_timeout
        if not bound.wait(self.start_timeout) or not port_box:
            exited = self.proc.poll()
            if exited is None and bound.is_set():
                # Its output ended without an address: it is exiting; let it finish saying how.
                try:
                    exited = self.proc.wait(5)
                except subprocess.TimeoutExpired:
                    pass
            self.stop()
            what = (f"exited with status {exited} before printing its address" if exited is not None
                    else f"printed no bound address within {self.start_timeout:.0f} s (see --start-timeout)")
            raise LaunchError(f"replica {self.index}: `{' '.join(self.cmd)}` {what}; its output:\n  "
                              + "\n  ".join(self.tail))
        endpoint = host_port(self._advertised_host(), port_box[0])
        # Spec goes to the address the server bound (a wildcard is reachable on loopback from here).
        local = host_port("127.0.0.1" if self.bind == "0.0.0.0" else "::1" if self.bind == "::" else self.bind,
                          port_box[0])
        try:
            description = spec_check(local, token, max(1.0, deadline - time.monotonic()))
        except LaunchError as e:
            self.stop()
            raise LaunchError(f"replica {self.index}: {e}") from None
        import ray  # noqa: PLC0415

        return {"endpoint": endpoint, "pid": self.proc.pid, "actor_pid": os.getpid(),
                "node": ray.util.get_node_ip_address(), "server": description}

    def poll(self) -> Optional[Tuple[int, List[str]]]:
        """None while the server runs; else (exit status, its last output lines)."""
        if self.proc is None or self.proc.poll() is None:
            return None
        return self.proc.returncode, list(self.tail)

    def stop(self) -> Optional[int]:
        """End the server (SIGTERM, then SIGKILL after 5 s) and reap it; returns its exit status."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def write_endpoints(path: Path, endpoints: Sequence[str], header: str) -> None:
    """Replace ``path`` with one endpoint a line, atomically (temporary file in the same folder, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(f"# {header}\n")
            f.writelines(f"{e}\n" for e in endpoints)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] routerlt_bridge.ray: {msg}", flush=True)


class Launcher:
    """The replicas of ``serve`` and their endpoints file. ``start()``, then ``check()`` as often as wanted (it
    restarts dead replicas and rewrites the file), then ``stop()``. Needs ``ray.init`` to have been called."""

    def __init__(self, env: str, replicas: int, endpoints_file: Path, routerlt: str, bind: str = "127.0.0.1",
                 token_file: Optional[str] = None, image_size: Optional[int] = None,
                 start_timeout: float = DEFAULT_START_TIMEOUT, runtime_env: Optional[dict] = None):
        self.ray = _import_ray()
        self.env, self.n, self.path = env, replicas, Path(endpoints_file).absolute()
        self.bind, self.token_file, self.start_timeout = bind, token_file, start_timeout
        # The LIBERO server runs on the actor's Python (PYTHON_PLACEHOLDER): a node's may live elsewhere.
        self.cmd = server_command(env, bind, routerlt, token_file, image_size, PYTHON_PLACEHOLDER)
        self.actor_cls = self.ray.remote(num_cpus=1, max_restarts=0)(ServerReplica)
        self.options = {"scheduling_strategy": "SPREAD"}
        if runtime_env:
            self.options["runtime_env"] = runtime_env
        self.slots: List[Optional[dict]] = [None] * replicas
        self.created_file = not self.path.exists()
        self.written = False  # a file this launcher never wrote is left as it was, whatever happens
        self.failures = [0] * replicas
        self.next_try = [0.0] * replicas

    def _spawn(self, i: int) -> dict:
        actor = self.actor_cls.options(**self.options).remote(i, self.cmd, self.bind, self.token_file,
                                                              self.start_timeout)
        try:
            info = self.ray.get(actor.start.remote(), timeout=self.start_timeout + 60)
        except self.ray.exceptions.GetTimeoutError:
            self.ray.kill(actor, no_restart=True)
            # The server has its own --start-timeout inside the actor, so this is an actor never scheduled.
            raise LaunchError(f"replica {i}: its actor did not start within {self.start_timeout + 60:.0f} s (no "
                              "free CPU for it on the cluster? see `ray status`)") from None
        except BaseException:
            self.ray.kill(actor, no_restart=True)
            raise
        _log(f"replica {i}: {info['endpoint']} up (server pid {info['pid']} on node {info['node']}, actor pid "
             f"{info['actor_pid']}; "
             f"{info['server']})")
        return {"actor": actor, **info}

    def _start_many(self, idx: Sequence[int]) -> Dict[int, BaseException]:
        # Replicas start concurrently: a LIBERO scene takes tens of seconds to build.
        errors: Dict[int, BaseException] = {}

        def one(i):
            try:
                self.slots[i] = self._spawn(i)
            except BaseException as e:  # noqa: BLE001 (reported by the caller, naming the replica)
                errors[i] = e

        threads = [threading.Thread(target=one, args=(i,)) for i in idx]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return errors

    def endpoints(self) -> List[str]:
        return [s["endpoint"] for s in self.slots if s is not None]

    def _write(self) -> None:
        live = self.endpoints()
        write_endpoints(self.path, live, f"routerlt_bridge.ray serve --env {self.env}: {len(live)} of {self.n} "
                        f"replicas up at {time.strftime('%Y-%m-%d %H:%M:%S')} (rewritten when one restarts)")
        self.written = True

    def start(self) -> List[str]:
        errors = self._start_many(range(self.n))
        if errors:
            self.stop()
            raise LaunchError("\n".join(_reason(i, e) for i, e in sorted(errors.items())))
        self._write()
        _log(f"{self.n} replicas listed in {self.path}: routerlt eval --env libero:@{self.path} …")
        return self.endpoints()

    def _dead(self, i: int) -> Optional[str]:
        """Why replica ``i`` is dead, or None while it serves."""
        s = self.slots[i]
        if s is None:
            return "not running"
        try:
            r = self.ray.get(s["actor"].poll.remote(), timeout=30)
        except self.ray.exceptions.GetTimeoutError:
            return None  # a busy worker: asked again at the next check
        except self.ray.exceptions.RayActorError as e:
            return f"its actor died ({type(e).__name__})"
        if r is None:
            return None
        status, tail = r
        return f"its server exited with status {status}" + (f"; last output: {tail[-1]}" if tail else "")

    def check(self) -> bool:
        """Restart every dead replica; returns whether the endpoints file was rewritten."""
        now = time.monotonic()
        dead = []
        for i in range(self.n):
            why = self._dead(i)
            if why is None or now < self.next_try[i]:
                continue
            s = self.slots[i]
            if s is not None:
                _log(f"replica {i} ({s['endpoint']}, server pid {s['pid']} on node {s['node']}) died: {why}; "
                     "restarting it")
                self._kill(s)
                self.slots[i] = None
            dead.append(i)
        if not dead:
            return False
        for i, e in self._start_many(dead).items():
            # Retried at a later check, backing off so that a server that cannot start does not spin.
            self.failures[i] += 1
            wait = min(60.0, 2.0 ** self.failures[i])
            self.next_try[i] = time.monotonic() + wait
            _log(f"{_reason(i, e)}; trying again in {wait:.0f} s")
        for i in dead:
            if self.slots[i] is not None:
                self.failures[i] = 0
        self._write()
        _log(f"{self.path} rewritten: {len(self.endpoints())} of {self.n} replicas")
        return True

    def _kill(self, s: dict) -> None:
        try:
            self.ray.get(s["actor"].stop.remote(), timeout=15)
        except Exception:  # noqa: BLE001 (a dead actor: PR_SET_PDEATHSIG has ended its server)
            pass
        try:
            self.ray.kill(s["actor"], no_restart=True)
        except Exception:  # noqa: BLE001
            pass

    def stop(self) -> None:
        """Stop every replica; remove the endpoints file if this launcher created it, else (if it wrote it) leave
        it listing none: its endpoints are gone."""
        live = [s for s in self.slots if s is not None]
        threads = [threading.Thread(target=self._kill, args=(s,)) for s in live]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        self.slots = [None] * self.n
        if not self.written:
            pass
        elif self.created_file:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
        elif self.path.exists():
            write_endpoints(self.path, [], f"routerlt_bridge.ray serve --env {self.env}: stopped at "
                            f"{time.strftime('%Y-%m-%d %H:%M:%S')}; no replica")
        if live:
            _log(f"stopped {len(live)} replicas")


def _reason(i: int, e: BaseException) -> str:
    cause = getattr(e, "cause", None)  # a RayTaskError wraps the actor's LaunchError
    text = str(cause) if isinstance(cause, LaunchError) else str(e)
    return text if text.startswith(f"replica {i}") else f"replica {i}: {text}"


# ----------------------------------------------------------------------------------------------------------------
# reproduce: one Ray task per seed, then the aggregating call


def run_logged(cmd: List[str], log: Path) -> Tuple[int, List[str], float, str]:
    """Run ``cmd`` with its output in ``log``; returns (exit status, last output lines, seconds, node)."""
    t = time.monotonic()
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as f:
        try:
            # The seed's process ends with its worker (a cancelled task, a stopped job) instead of training on.
            rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, preexec_fn=_die_with_parent).returncode
        except OSError as e:
            f.write(f"cannot run {cmd[0]}: {e}\n")
            rc = 127
    with open(log, errors="replace") as f:
        tail = list(collections.deque((line.rstrip("\n") for line in f), maxlen=OUTPUT_TAIL_LINES))
    try:
        import ray  # noqa: PLC0415

        node = ray.util.get_node_ip_address()
    except ImportError:
        node = "local"
    return rc, tail, time.monotonic() - t, node


def reproduce(task: str, seeds: int, run: Path, routerlt: str, extra: Sequence[str], num_cpus: float = 1.0,
              runtime_env: Optional[dict] = None) -> int:
    """Every seed as a Ray task, then the aggregating call on this machine; returns the exit status."""
    ray = _import_ray()
    run = Path(run).absolute()
    base = [routerlt, "reproduce", "--task", task, "--seeds", str(seeds), "--run", str(run), *extra]
    opts = {"num_cpus": num_cpus, **({"runtime_env": runtime_env} if runtime_env else {})}
    remote = ray.remote(run_logged).options(**opts)
    refs = {}
    for s in range(seeds):
        refs[remote.remote(base + ["--only-seed", str(s)], run / f"ray-seed{s}.log")] = s
    _log(f"{seeds} seeds of {task} submitted as Ray tasks ({num_cpus:g} CPU each) on {run}")
    results: Dict[int, Tuple[int, List[str], float, str]] = {}
    pending = list(refs)
    while pending:
        try:
            ready, pending = ray.wait(pending, num_returns=1)
        except KeyboardInterrupt:
            for r in pending:
                ray.cancel(r, force=True)
            waiting = sorted(refs[r] for r in pending)
            print(f"\ninterrupted: cancelled seed{'s' if len(waiting) > 1 else ''} "
                  f"{', '.join(map(str, waiting))}; finished seeds stay cached in {run}", file=sys.stderr,
                  flush=True)
            return 130
        s = refs[ready[0]]
        try:
            results[s] = ray.get(ready[0])
        except ray.exceptions.RayError as e:
            results[s] = (-1, [f"the Ray task failed: {e}"], 0.0, "?")
        rc, tail, secs, node = results[s]
        what = "done" if rc == 0 else f"FAILED (exit status {rc})"
        _log(f"seed {s}: {what} in {secs:.1f} s on node {node} ({len(results)}/{seeds}); log {run}/ray-seed{s}.log")
    print("\nseed  status    seconds  node", flush=True)
    for s in range(seeds):
        rc, _, secs, node = results[s]
        print(f"{s:>4}  {'ok' if rc == 0 else f'exit {rc}':<8}  {secs:>7.1f}  {node}")
    failed = [s for s in range(seeds) if results[s][0] != 0]
    if failed:
        for s in failed:
            print(f"\nseed {s} failed (exit status {results[s][0]}); last lines of {run}/ray-seed{s}.log:\n  "
                  + "\n  ".join(results[s][1]), file=sys.stderr)
        print(f"\nerror: seed{'s' if len(failed) > 1 else ''} {', '.join(map(str, failed))} failed; the report is "
              "not aggregated (the seeds that succeeded are cached: rerun to retry only the failed ones)",
              file=sys.stderr, flush=True)
        return 1
    _log(f"every seed cached; aggregating: {' '.join(base)}")
    rc = subprocess.run(base).returncode
    if rc != 0:
        print(f"error: the aggregating `routerlt reproduce` exited with status {rc}", file=sys.stderr)
        return rc
    _log(f"report: {run / 'report.json'}")
    return 0


# ----------------------------------------------------------------------------------------------------------------
# Command line


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m routerlt_bridge.ray", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    sv = sub.add_parser("serve", help="env servers as Ray actors, listed in an endpoints file")
    sv.add_argument("--env", required=True, help="embedded:pick-place, embedded:cable-insertion or libero")
    sv.add_argument("--replicas", type=int, default=1, help="servers to start (one CPU each, spread over nodes)")
    sv.add_argument("--endpoints-file", default="endpoints.txt",
                    help="where to list the servers (routerlt eval --env libero:@FILE)")
    sv.add_argument("--bind", default="127.0.0.1", help="IP each server binds (port 0: a free one); "
                    "a non-loopback IP needs --token-file")
    sv.add_argument("--token-file", help="shared token every call must carry, passed to each server "
                    "(required for a non-loopback --bind; the same path on every node)")
    sv.add_argument("--image-size", type=int, help="camera size the servers render (their --image-size)")
    sv.add_argument("--poll-interval", type=float, default=2.0, help="seconds between liveness checks")
    sv.add_argument("--start-timeout", type=float, default=DEFAULT_START_TIMEOUT,
                    help="seconds a server may take to bind and answer Spec")
    rp = sub.add_parser("reproduce", help="`routerlt reproduce` with one Ray task per seed, then the report",
                        epilog="Other arguments (--profile, --episodes, --grad-shards, …) go to every "
                        "`routerlt reproduce` call.")
    rp.add_argument("--task", required=True, help="pick-place or cable-insertion")
    rp.add_argument("--seeds", type=int, required=True, help="training seeds (0 … N−1)")
    rp.add_argument("--run", required=True, help="run directory, shared by every node")
    rp.add_argument("--num-cpus", type=float, default=1.0, help="CPUs Ray reserves for each seed's task")
    for q in (sv, rp):
        q.add_argument("--address", help="Ray cluster to join (auto, HOST:PORT); default: start a local one")
        q.add_argument("--routerlt", default=os.environ.get("ROUTERLT_BIN") or "routerlt",
                       help="routerlt binary (default $ROUTERLT_BIN, else routerlt on PATH)")
    return p


def _resolve_bin(p: argparse.ArgumentParser, routerlt: str) -> str:
    # A path given here is made absolute (Ray workers run elsewhere); a bare name is looked up on PATH, and is
    # only required to exist here when this machine would run it.
    if os.sep in routerlt:
        path = Path(routerlt).absolute()
        if not (path.is_file() and os.access(path, os.X_OK)):
            p.error(f"--routerlt {routerlt}: not an executable file")
        return str(path)
    found = shutil.which(routerlt)
    if found is None:
        p.error(f"--routerlt {routerlt}: not found on PATH (give the binary's path, or set $ROUTERLT_BIN)")
    return found


def _connect(address: Optional[str]) -> Tuple[object, bool, Optional[dict]]:
    """(ray, whether this call initialized it, the runtime_env for actors and tasks)."""
    ray = _import_ray()
    import routerlt_bridge  # noqa: PLC0415

    pkg = str(Path(routerlt_bridge.__file__).resolve().parent)
    if ray.is_initialized():
        # Someone else's job (a test, a notebook): actors find the package through PYTHONPATH on this filesystem.
        parent = str(Path(pkg).parent)
        return ray, False, {"env_vars": {"PYTHONPATH": os.pathsep.join(
            [parent] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))}}
    # The job ships this package to every node, so that its actors run the code this command runs.
    try:
        ray.init(address=address, runtime_env={"py_modules": [pkg]}, include_dashboard=False, log_to_driver=True)
    except (ConnectionError, ValueError, RuntimeError) as e:
        raise LaunchError(f"--address {address}: cannot join the Ray cluster: {e}") from None
    return ray, True, None


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = _parser()
    a, extra = p.parse_known_args(argv)
    if a.cmd == "serve" and extra:
        p.error(f"unrecognized arguments: {' '.join(extra)}")
    if a.cmd == "serve":
        if a.env not in ENV_CHOICES:
            p.error(f"--env {a.env!r}: expected one of {', '.join(ENV_CHOICES)}")
        if a.replicas < 1:
            p.error(f"--replicas {a.replicas}: must be at least 1")
        try:
            check_bind_host(a.bind, a.token_file)
        except LaunchError as e:
            p.error(str(e))
        if a.token_file:
            from .env_server import TokenError, read_token  # noqa: PLC0415

            try:
                read_token(a.token_file)
            except TokenError as e:
                p.error(f"--token-file: {e}")
            a.token_file = str(Path(a.token_file).absolute())
        if a.image_size is not None and not 8 <= a.image_size <= 1024:
            p.error(f"--image-size {a.image_size}: must be in 8..=1024")
        routerlt = _resolve_bin(p, a.routerlt) if a.env != "libero" else a.routerlt
    else:
        if a.task not in EMBEDDED_TASKS:
            p.error(f"--task {a.task!r}: expected {' or '.join(EMBEDDED_TASKS)}")
        if a.seeds < 1:
            p.error(f"--seeds {a.seeds}: must be at least 1")
        if a.num_cpus <= 0:
            p.error(f"--num-cpus {a.num_cpus}: must be positive")
        for flag in ("--only-seed", "--task", "--seeds", "--run"):
            if any(x == flag or x.startswith(flag + "=") for x in extra):
                p.error(f"{flag} among the arguments passed to routerlt reproduce: this command sets it")
        routerlt = _resolve_bin(p, a.routerlt)
    try:
        ray, owned, runtime_env = _connect(a.address)
    except LaunchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        if a.cmd == "reproduce":
            # SIGTERM (a scheduler's stop) cancels the seeds as Ctrl-C does, rather than orphaning them.
            def interrupt(*_):
                raise KeyboardInterrupt

            old = {s: signal.signal(s, interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
            try:
                return reproduce(a.task, a.seeds, Path(a.run), routerlt, extra, a.num_cpus, runtime_env)
            finally:
                for s, h in old.items():
                    signal.signal(s, h)
        return _serve(a, routerlt, runtime_env)
    except LaunchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        if owned:
            ray.shutdown()


def _serve(a: argparse.Namespace, routerlt: str, runtime_env: Optional[dict]) -> int:
    done = threading.Event()

    # The first signal stops after the replicas being started are up (then all are stopped together); a second
    # one interrupts at once (replicas still starting end with this job, their servers with their actors).
    def on_signal(*_):
        if done.is_set():
            raise KeyboardInterrupt
        done.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    launcher = Launcher(a.env, a.replicas, Path(a.endpoints_file), routerlt, bind=a.bind, token_file=a.token_file,
                        image_size=a.image_size, start_timeout=a.start_timeout, runtime_env=runtime_env)
    try:
        launcher.start()
        _log("serving; Ctrl-C stops every replica")
        while not done.wait(a.poll_interval):
            launcher.check()
    finally:
        launcher.stop()
        for s, h in old.items():
            signal.signal(s, h)
    return 0


if __name__ == "__main__":
    # Run under the module's real name, so that Ray refers workers to `routerlt_bridge.ray.ServerReplica`
    # instead of pickling this `__main__`'s classes by value.
    from routerlt_bridge.ray import main as _main

    sys.exit(_main())
