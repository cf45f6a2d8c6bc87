"""Print a session's body frames, one JSON line each: `python -m streamcap.client <URI> [--since N]`.

URI: zenoh://<session>@<endpoint>[,<endpoint>][?mode=client&config=FILE] or a recording path;
through a Zenoh router: --zenoh-mode client --zenoh-config FILE (TLS, authentication). Lines:
{"frame": int, "track": int, "timestamp_ns": int, "status": str, "keypoints3d": [[x, y, z, c] x 135], "evidence": str}
preceded by one {"skeleton": {...}} line (model name, joint count) when the engine published one.
"evidence" (only when the frame carries it): one letter per keypoint as in JSON Lines files,
m measured, p predicted, i placed by the body model only, - missing.

Exit status: 0 when the stream ended (the engine ended the session, the idle timeout passed, the
recording was read) after at least one body frame; 1 with a one-line reason on stderr when the URI
is malformed, the recording is missing, no engine answered within --wait, no body frame came, or
the engine went away without ending the session (killed); 130 / 143 on Ctrl-C / SIGTERM; a closed
stdout (`| head`) ends it quietly (141). `--debug` shows tracebacks. A truncated recording is read
up to its last complete chunk, with a warning on stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

import numpy as np

from streamcap.client import open_stream
from streamcap.console import run_guarded
from streamcap.keypoints.evidence import to_letters

PROG = "python -m streamcap.client"


def stream_lines(args: argparse.Namespace) -> int:
    live = args.uri.startswith("zenoh:")
    if not live and (args.zenoh_mode or args.zenoh_config):
        raise ValueError(f"--zenoh-mode/--zenoh-config: {args.uri} is a recording; they apply to a zenoh:// URI")
    kwargs = {"since": args.since, "idle_timeout_s": args.idle_timeout, "wait_s": args.wait, "mode": args.zenoh_mode,
              "zenoh_config": args.zenoh_config} if live else ({"since": args.since} if args.since is not None else {})
    bodies = 0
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
            bodies += 1
    if bodies == 0:
        why = f"within the idle timeout ({args.idle_timeout:g} s)" if live else "in the recording"
        raise RuntimeError(f"no body frames from {args.uri} {why}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("uri")
    p.add_argument("--since", type=int, default=None, help="also fetch frames >= N from the engine's history (live)")
    p.add_argument("--idle-timeout", type=float, default=5.0, help="stop after this many seconds without a frame (live)")
    p.add_argument("--wait", type=float, default=30.0,
                   help="seconds to wait for the engine to come up (live; a client that waited gets the take from frame 0)")
    p.add_argument("--zenoh-mode", choices=("peer", "client"), default=None,
                   help="Zenoh mode (live; default: the URI's or the config file's, else peer): client through a router")
    p.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="a Zenoh JSON5 config file (live: TLS, authentication; README: Deploying across machines)")
    p.add_argument("--no-keypoints", action="store_true", help="leave keypoints3d out of the lines")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.WARNING, format=f"{PROG}: %(levelname)s: %(message)s")
    return run_guarded(PROG, lambda: stream_lines(args), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
