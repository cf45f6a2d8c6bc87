#!/usr/bin/env python
"""Benchmark the body-model forward: full mesh vs keypoints-only, batch 1/2/8, float32, CPU.

    python tools/bench_body.py [--smplx PATH] [--threads 1] [--repeats 7] [--json out/bench_body.json]

Models: an SMPL-X file (--smplx, else a synthetic one in the SMPL-X layout written to a temp dir
by tools/make_synthetic_smplx.py; same array sizes as the real SMPL-X 1.0 file) and the embedded
default model when streamcap.body.default_model exists (skipped with a note otherwise).
Columns: forward (no grad), forward + backward of the keypoints (what a gradient solver pays),
in milliseconds (best of --repeats blocks of timed calls, each block's mean).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from streamcap.body import BodyModel, load_model
from streamcap.console import run_tool

REPO = Path(__file__).resolve().parents[1]
BATCHES = (1, 2, 8)


def _synthetic_smplx(tmp: Path) -> Path:
    spec = importlib.util.spec_from_file_location("make_synthetic_smplx", REPO / "tools" / "make_synthetic_smplx.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.write_synthetic_smplx(tmp, "npz")


def _params(batch: int, num_betas: int, num_expression: int, grad: bool) -> dict:
    g = torch.Generator().manual_seed(batch)
    shapes = dict(betas=num_betas, expression=num_expression, global_orient=3, body_pose=63,
                  left_hand_pose=45, right_hand_pose=45, jaw_pose=3, transl=3)
    return {k: (torch.randn(batch, n, generator=g) * 0.3).requires_grad_(grad) for k, n in shapes.items() if n}


def _time(fn, calls: int, repeats: int) -> float:
    for _ in range(3):
        fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best * 1e3


def bench_model(model: BodyModel, repeats: int) -> list[dict]:
    rows = []
    for batch in BATCHES:
        for mode in ("full", "keypoints_only"):
            ko = mode == "keypoints_only"
            p = _params(batch, model.num_betas, model.num_expression, grad=False)
            calls = 20 if ko else 3
            with torch.no_grad():
                fwd = _time(lambda: model(**p, keypoints_only=ko), calls, repeats)
            pg = _params(batch, model.num_betas, model.num_expression, grad=True)

            def fwd_bwd():
                out = model(**pg, keypoints_only=ko)
                (out.keypoints.sum() + (out.vertices.sum() if out.vertices is not None else 0)).backward()

            both = _time(fwd_bwd, calls, repeats)
            rows.append(dict(model=model.data.name, batch=batch, mode=mode, forward_ms=round(fwd, 4),
                             forward_backward_ms=round(both, 4),
                             skinned_vertices=int(model.sub_index.numel() if ko else model.data.num_vertices)))
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--smplx", help="SMPL-X .npz/.pkl (default: a synthetic one in the same layout)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", default=str(REPO / "out" / "bench_body.json"))
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    rows, notes = [], []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(a.smplx) if a.smplx else _synthetic_smplx(Path(tmp))
        if not a.smplx:
            notes.append("SMPL-X timings use a synthetic file in the exact SMPL-X layout (same sizes)")
        rows += bench_model(load_model(path, dtype=torch.float32), a.repeats)
    if importlib.util.find_spec("streamcap.body.default_model") is not None:
        rows += bench_model(load_model("default", dtype=torch.float32), a.repeats)
    else:
        notes.append("default model skipped: streamcap.body.default_model does not exist yet")
    print(f"{'model':<16} {'batch':>5} {'mode':<15} {'verts':>6} {'fwd ms':>9} {'fwd+bwd ms':>11}")
    for r in rows:
        print(f"{r['model']:<16} {r['batch']:>5} {r['mode']:<15} {r['skinned_vertices']:>6} "
              f"{r['forward_ms']:>9.3f} {r['forward_backward_ms']:>11.3f}")
    for n in notes:
        print("note:", n)
    out = Path(a.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(rows=rows, notes=notes, threads=a.threads, dtype="float32",
                                   torch=torch.__version__, machine=platform.processor() or platform.machine(),
                                   python=sys.version.split()[0]), indent=2))
    print("wrote", out)


if __name__ == "__main__":
    sys.exit(run_tool("tools/bench_body.py", main))
