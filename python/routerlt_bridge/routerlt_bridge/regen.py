"""Regenerate ``routerlt_bridge/_proto`` from ``proto/routerlt/v1/bridge.proto``.

``python -m routerlt_bridge.regen`` (needs ``grpcio-tools>=1.75,<1.76``: its protobuf 6.31 gencode runs on the
protobuf 6.x runtime LeRobot pins and, with a one-time warning, on 7.x). The stubs are committed so that
installing the package needs no compiler; CI checks they are current (``test_bridge.py``).
"""

from __future__ import annotations

import re
import sys
import tempfile
from pathlib import Path

PKG = Path(__file__).resolve().parent
PROTO_ROOT = PKG.parents[2] / "proto"


def generate(out: Path) -> None:
    from grpc_tools import protoc  # noqa: PLC0415

    args = ["protoc", f"-I{PROTO_ROOT}", f"--python_out={out}", f"--grpc_python_out={out}", "routerlt/v1/bridge.proto"]
    if protoc.main(args) != 0:
        raise SystemExit("protoc failed")
    grpc_py = out / "routerlt" / "v1" / "bridge_pb2_grpc.py"
    text = re.sub(r"^from routerlt\.v1 import bridge_pb2 as", "from . import bridge_pb2 as", grpc_py.read_text(), flags=re.M)
    grpc_py.write_text(text)


def main() -> int:
    with tempfile.TemporaryDirectory() as d:
        generate(Path(d))
        for f in ("bridge_pb2.py", "bridge_pb2_grpc.py"):
            (PKG / "_proto" / f).write_text((Path(d) / "routerlt" / "v1" / f).read_text())
    print(f"regenerated {PKG / '_proto'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
