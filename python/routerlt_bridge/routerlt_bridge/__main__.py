"""``python -m routerlt_bridge libero|smolvla [...]``: run one bridge server in the foreground."""

from __future__ import annotations

import argparse
import signal
import sys
import threading


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="routerlt_bridge", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    lib = sub.add_parser("libero", help="serve a real LIBERO-Object scene (EnvService)")
    lib.add_argument("--addr", default="127.0.0.1:50061")
    lib.add_argument("--image-size", type=int, default=128)
    lib.add_argument("--suite", default="libero_object")
    lib.add_argument("--max-steps", type=int, default=280)
    lib.add_argument("--no-flip", action="store_true", help="send frames as MuJoCo renders them (upside down)")
    sv = sub.add_parser("smolvla", help="serve LeRobot SmolVLA from a local checkpoint (GeneralistService)")
    sv.add_argument("--addr", default="127.0.0.1:50062")
    sv.add_argument("--checkpoint", required=True, help="local directory with config.json + model.safetensors")
    sv.add_argument("--cameras", default="agentview=observation.images.image,eye_in_hand=observation.images.image2",
                    help="bridge camera name = policy image feature, comma separated")
    sv.add_argument("--image-size", type=int, default=128, help="size of the frames the env sends")
    sv.add_argument("--device", default="cpu")
    for q in (lib, sv):
        q.add_argument("--token-file", help="file holding the shared token every call must carry "
                       "(required for a non-loopback --addr)")
        q.add_argument("--tls-cert", help="TLS certificate chain (PEM); with --tls-key the server speaks TLS")
        q.add_argument("--tls-key", help="TLS private key (PEM) of --tls-cert")
    a = p.parse_args(argv)

    from .env_server import TokenError, check_bind, read_token  # noqa: PLC0415

    try:
        token = read_token(a.token_file) if a.token_file else None
        check_bind(a.addr, token)
    except TokenError as e:
        p.error(f"--token-file: {e}" if a.token_file else f"--addr: {e}")
    if (a.tls_cert is None) != (a.tls_key is None):
        p.error("--tls-cert and --tls-key go together")
    tls = None
    if a.tls_cert:
        try:
            with open(a.tls_cert, "rb") as c, open(a.tls_key, "rb") as k:
                tls = (c.read(), k.read())
        except OSError as e:
            p.error(f"--tls-cert/--tls-key: {e}")

    if a.cmd == "libero":
        from .env_server import serve_env  # noqa: PLC0415
        from .libero_env import LiberoObject  # noqa: PLC0415

        # Built on the server's env thread, where its MuJoCo context then lives.
        def make():
            return LiberoObject(image_size=a.image_size, suite=a.suite, max_steps=a.max_steps, flip=not a.no_flip)

        server, port = serve_env(make, a.addr, token=token, tls=tls)
        what = f"LIBERO {a.suite}, {a.image_size} px"
    else:
        from .smolvla import serve_smolvla  # noqa: PLC0415

        server, port, what = serve_smolvla(a.checkpoint, a.addr, a.cameras, a.image_size, a.device,
                                           token=token, tls=tls)
    what += ", TLS" if tls else ""
    what += ", token required" if token else ""
    print(f"routerlt_bridge {a.cmd}: listening on port {port} ({what})", flush=True)
    done = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: done.set())
    done.wait()
    server.stop(grace=1.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
