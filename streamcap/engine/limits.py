"""Caps on what one input may cost the engine (docs/SCHEMA.md "Input limits").

Inputs come from files and from peers on the network; without caps one view with 1000 people
costs a tracker step seconds and gigabytes, and one huge or deeply nested file stops an offline
run. Every cap rejects one view (or one camera message), never the session, and the rejection is
counted with its reason: "<camera>: over_cap" in PipelineStats.rejected_by_reason for views a
reader or the engine left out, "sync_<reason>:<camera>" in dropped_by_reason for live messages.
The values are the [engine] keys of the same names (streamcap.engine.config.EngineConfig).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from streamcap.frames import Detection2D, MultiViewFrame

OVER_CAP = "over the cap"  # in a rejection reason: counted as "<camera>: over_cap"


@dataclass(frozen=True)
class InputLimits:
    """max_people_per_view: detections one view may hold; max_detections_per_frame: detections
    of all views of one frame together; max_input_bytes: size of one input file or camera message;
    image_margin: how far outside its image (as a fraction of the image's width/height) a
    confident keypoint may lie in a live camera message."""

    max_people_per_view: int = 64
    max_detections_per_frame: int = 256
    max_input_bytes: int = 4 * 1024 * 1024
    image_margin: float = 0.5

    @classmethod
    def from_config(cls, engine) -> InputLimits:
        """From [engine] (streamcap.engine.config.EngineConfig)."""
        return cls(**{f.name: getattr(engine, f.name) for f in dataclasses.fields(cls)})


def outside_image(detections: list[Detection2D], size: tuple[int, int], margin: float) -> bool:
    """True when a confident keypoint lies more than `margin` image sizes outside the image."""
    if not detections:
        return False
    w, h = size
    kp = np.stack([d.keypoints for d in detections])  # (N, 135, 3): one vectorised check per view
    x, y = kp[..., 0], kp[..., 1]
    outside = (x < -margin * w) | (x > (1 + margin) * w) | (y < -margin * h) | (y > (1 + margin) * h)
    return bool((outside & (kp[..., 2] > 0)).any())


def cap_frame(frame: MultiViewFrame, limits: InputLimits) -> MultiViewFrame:
    """The frame with every view over max_people_per_view left out, then the largest views left
    out until the frame holds at most max_detections_per_frame; each left-out view is named in
    `rejected`. Returns `frame` itself when nothing is over a cap."""
    views = dict(frame.views)
    rejected = []
    for cam, dets in frame.views.items():
        if len(dets) > limits.max_people_per_view:
            views[cam] = []
            rejected.append(f"{cam}: {OVER_CAP}: {len(dets)} detections > engine.max_people_per_view = "
                            f"{limits.max_people_per_view} (view left out)")
    total = sum(len(d) for d in views.values())
    for cam in sorted(views, key=lambda c: -len(views[c])):
        if total <= limits.max_detections_per_frame:
            break
        total -= len(views[cam])
        rejected.append(f"{cam}: {OVER_CAP}: the frame's views hold more than engine.max_detections_per_frame = "
                        f"{limits.max_detections_per_frame} detections ({len(views[cam])} in this view, left out)")
        views[cam] = []
    if not rejected:
        return frame
    # a left-out view's candidate peaks name detections that are gone
    candidates = {c: k for c, k in frame.candidates.items() if views.get(c)} if frame.candidates else frame.candidates
    return dataclasses.replace(frame, views=views, rejected=[*frame.rejected, *rejected], candidates=candidates)
