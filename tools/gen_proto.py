"""Generate the Python bindings of the wire schema (streamcap_pb2.py + .pyi) with grpcio-tools.

    .venv/bin/python tools/gen_proto.py            # regenerate into streamcap/io/schema/
    .venv/bin/python tools/gen_proto.py --out DIR  # write elsewhere (the staleness test does)

The generated code is committed; tests/test_schema.py fails when it is stale.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from streamcap.console import run_tool

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "streamcap" / "io" / "schema"
PROTO = SCHEMA_DIR / "streamcap.proto"


def generate(out_dir: Path, proto: Path = PROTO) -> list[Path]:
    """Run protoc (bundled with grpcio-tools) on `proto`; return the files written to `out_dir`."""
    try:
        from grpc_tools import protoc
    except ImportError as e:  # a maintainer tool: say what to install
        raise SystemExit("tools/gen_proto.py needs grpcio-tools: pip install 'streamcap[test]'") from e
    import grpc_tools

    out_dir.mkdir(parents=True, exist_ok=True)
    include = Path(grpc_tools.__file__).parent / "_proto"
    args = [
        "protoc",
        f"-I{proto.parent}",
        f"-I{include}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        str(proto),
    ]
    if protoc.main(args) != 0:
        raise SystemExit(f"protoc failed on {proto}")
    stem = proto.stem + "_pb2"
    return [out_dir / f"{stem}.py", out_dir / f"{stem}.pyi"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=SCHEMA_DIR, help="output folder (default: %(default)s)")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(run_tool("tools/gen_proto.py", main))
