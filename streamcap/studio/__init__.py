"""The synthetic capture studio: seeded multi-person scenes, a virtual rig, simulated 2D detections.

    capture = render_scene("handshake", num_people=2, num_views=8, num_frames=300, seed=1)
    capture.frames      # list[MultiViewFrame]: shuffled detections, no identity
    capture.truth       # per frame: person id -> keypoints3d (135, 4), SMPL-X params, visibility
    rig, frames = stream_scene("walk", num_frames=100_000)   # lazily simulated, for live-like sources
    streamcap.io.synthetic_dataset.write_dataset(capture, "out/")   # OpenPose JSON, calibration, ground truth
"""

from streamcap.studio.capture import FrameTruth, PersonTruth, SyntheticCapture, render_scene, stream_scene
from streamcap.studio.detector import FALSE_POSITIVE_LABEL, DetectorModel
from streamcap.studio.motion import PAIR_PRESETS, PRESETS
from streamcap.studio.people import People, people_from_params, simulate_people
from streamcap.studio.rig import make_rig

__all__ = ["FALSE_POSITIVE_LABEL", "PAIR_PRESETS", "PRESETS", "DetectorModel", "FrameTruth", "People", "PersonTruth",
           "SyntheticCapture", "make_rig", "people_from_params", "render_scene", "simulate_people", "stream_scene"]
