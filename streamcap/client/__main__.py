"""Print a session's body frames, one JSON line each: `python -m streamcap.client <URI> [--since N]`.

URI: zenoh://<session>@<endpoint>[,<endpoint>] or a recording path. Lines:
{"frame": int, "track": int, "timestamp_ns": int, "status": str, "keypoints3d": [[x, y, z, c] x 135], "evidence": str}
preceded by one {"skeleton": {...}} line (model name, joint count) when the engine published one.
"evidence" (only when the frame carries it): one letter per keypoint as in JSON Lines files,
m measured, p predicted, i placed by the body model only, - missing.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from streamcap.client import open_stream
from streamcap.keypoints.evidence import to_letters


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m streamcap.client", description=__doc__.splitlines()[0])
    p.add_argument("uri")
    p.add_argument("--since", type=int, default=None, help="also fetch frames >= N from the engine's history (live)")
    p.add_argument("--idle-timeout", type=float, default=5.0, help="stop after this many seconds without a frame (live)")
    p.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the engine to come up (live)")
    p.add_argument("--no-keypoints", action="store_true", help="leave keypoints3d out of the lines")
    args = p.parse_args(argv)
    kwargs = {"since": args.since, "idle_timeout_s": args.idle_timeout, "wait_s": args.wait} if args.uri.startswith("zenoh://") else \
        ({"since": args.since} if args.since is not None else {})
    with open_stream(args.uri, **kwargs) as stream:
        sk = stream.skeleton()
        if sk is not None:
            print(json.dumps({"skeleton": {"model_name": sk["model_name"], "joints": len(sk["joint_names"]),
                                           "keypoints": len(sk["keypoint_names"])}}), flush=True)
        for b in stream:
            line = {"frame": b.frame_index, "track": b.track_id, "timestamp_ns": b.timestamp_ns, "status": b.status}
            if not args.no_keypoints and b.keypoints3d is not None:
                line["keypoints3d"] = np.round(b.keypoints3d.astype(np.float64), 6).tolist()
            if b.keypoint_evidence is not None:
                line["evidence"] = to_letters(b.keypoint_evidence)
            print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
