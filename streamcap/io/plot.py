"""`streamcap inspect --plot`: a recording's session over time in one picture (matplotlib).

Three panels sharing the time axis (seconds of capture time): people (one lane per track, a mark
per output frame, crosses where the output was not a fit from that frame), per-stage latency of
each frame (ms, log scale, from BodyFrame.latency), and fit quality (body reprojection error per
track, px).
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never a window
import matplotlib.pyplot as plt  # noqa: E402

from streamcap.io import recording as R  # noqa: E402
from streamcap.io.foxglove_scene import track_color  # noqa: E402

NOT_FITTED = ("predicted", "rolled_back", "inconsistent", "single_view")


def session_series(path: str | Path) -> dict:
    """Per-frame series of a recording: {"tracks": {id: {"t", "status", "reprojection_body_px"}},
    "latency_ms": {stage: (t, ms)} (one value per frame), "frames_t": [...], "session": id}."""
    tracks: dict[int, dict[str, list]] = defaultdict(lambda: {"t": [], "status": [], "reprojection_body_px": []})
    latency: dict[str, tuple[list, list]] = defaultdict(lambda: ([], []))
    with R.RecordingReader(path) as reader:
        session = reader.session_info().session_id
        start = reader.summary().start_ns
        frames_t = [(m.log_time_ns - start) / 1e9 for m in reader.messages(R.TOPIC_INPUT_FRAMES)]
        last_frame = None
        for m in reader.messages(R.TOPIC_BODY):
            b = m.message
            t = (b.timestamp_ns - start) / 1e9
            tr = tracks[b.track_id]
            tr["t"].append(t)
            tr["status"].append(R.pb.FitStatus.Name(b.quality.status).removeprefix("FIT_STATUS_").lower())
            tr["reprojection_body_px"].append(b.quality.reprojection_body_px)
            if b.frame_index != last_frame:  # stages are per frame: every person of a frame carries the same
                last_frame = b.frame_index
                for s in b.latency:
                    latency[s.stage][0].append(t)
                    latency[s.stage][1].append(s.duration_ns / 1e6)
    return {"session": session, "tracks": dict(tracks), "latency_ms": dict(latency), "frames_t": frames_t}


def plot_recording(path: str | Path, out: str | Path) -> dict:
    """Write the three-panel PNG of `path` to `out`; returns the series plotted (session_series)."""
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"inspect --plot {out}: expected a .png path")
    data = session_series(path)
    fig, (ax_people, ax_lat, ax_fit) = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True,
                                                    gridspec_kw={"height_ratios": [1, 1.3, 1.3]})
    ids = sorted(data["tracks"])
    for lane, tid in enumerate(ids):
        tr = data["tracks"][tid]
        c = track_color(tid)
        rgb = (c.r, c.g, c.b)
        ax_people.plot(tr["t"], [lane] * len(tr["t"]), "|", color=rgb, markersize=10)
        bad = [t for t, s in zip(tr["t"], tr["status"]) if s in NOT_FITTED]
        if bad:
            ax_people.plot(bad, [lane] * len(bad), "x", color="black", markersize=6)
        fit = [(t, e) for t, e in zip(tr["t"], tr["reprojection_body_px"]) if math.isfinite(e)]
        if fit:
            ax_fit.plot(*zip(*fit), ".-", color=rgb, markersize=3, linewidth=1, label=f"track {tid}")
    ax_people.set_yticks(range(len(ids)), [f"track {t}" for t in ids])
    ax_people.set_ylim(-0.7, max(len(ids), 1) - 0.3)
    ax_people.set_title(f"{Path(path).name} (session {data['session']}): {len(data['frames_t'])} frames, "
                        f"{len(ids)} tracks   (x: output not fitted from that frame)", fontsize=10)
    for stage, (t, ms) in data["latency_ms"].items():
        ax_lat.plot(t, ms, linewidth=1.8 if stage == "total" else 1, label=stage)
    if data["latency_ms"]:
        ax_lat.set_yscale("log")
        ax_lat.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax_lat.set_ylabel("latency per stage (ms)")
    ax_fit.set_ylabel("body reprojection (px)")
    if ids:
        ax_fit.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax_fit.set_xlabel("capture time (s)")
    for ax in (ax_people, ax_lat, ax_fit):
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return data
