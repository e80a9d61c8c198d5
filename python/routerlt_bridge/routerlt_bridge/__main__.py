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
    a = p.parse_args(argv)

    if a.cmd == "libero":
        from .env_server import serve_env  # noqa: PLC0415
        from .libero_env import LiberoObject  # noqa: PLC0415

        env = LiberoObject(image_size=a.image_size, suite=a.suite, max_steps=a.max_steps, flip=not a.no_flip)
        server, port = serve_env(env, a.addr)
        what = env.describe()
    else:
        from .smolvla import serve_smolvla  # noqa: PLC0415

        server, port, what = serve_smolvla(a.checkpoint, a.addr, a.cameras, a.image_size, a.device)
    print(f"routerlt_bridge {a.cmd}: listening on port {port} ({what})", flush=True)
    done = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: done.set())
    done.wait()
    server.stop(grace=1.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
