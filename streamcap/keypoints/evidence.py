"""What each output keypoint rests on: its evidence code, one uint8 per keypoint (135,).

MEASURED: triangulated from >= 2 views of this frame (or, for a fitted body, a model keypoint whose
detections >= 2 views held this frame); its confidence is the measurement's.
PREDICTED: carried from the track (a joint missing this frame filled with the track's prediction,
or a whole body predicted from its motion); its confidence is the track's, scaled down.
MODEL: placed by the body model only (no view, or one view, saw it this frame: fingers of an unseen
hand, the face of a person seen from behind); its confidence is 0.
SINGLE_VIEW: seen by one view only this frame; its depth is not measured but taken from the floor
or the body's size (streamcap.tracking.single_view); its confidence is the detection's, scaled down.
MISSING: no position at all (NaN xyz).

Carried by PersonFit.keypoint_evidence, BodyFrame.keypoint_evidence (bytes, enum KeypointEvidence
of the wire schema), JSON Lines "evidence" (`to_letters`), npz keypoint_evidence (T, 135);
docs/CONVENTIONS.md, "Keypoint evidence and confidence". None / empty / absent: unknown.
"""

from __future__ import annotations

import numpy as np

MISSING, MODEL, PREDICTED, MEASURED, SINGLE_VIEW = 0, 1, 2, 3, 4
NAMES = ("missing", "model", "predicted", "measured", "single_view")
# one character per keypoint in JSON Lines ("evidence": "mmmi-...")
LETTERS = "-ipms"


def to_letters(evidence: np.ndarray) -> str:
    """(135,) codes -> a string of one letter per keypoint ('m' measured, 'p' predicted, 'i' implied by the model,
    's' seen by a single view, '-' missing)."""
    return "".join(LETTERS[int(e)] for e in np.asarray(evidence).reshape(-1))


def from_letters(text: str) -> np.ndarray:
    """Inverse of `to_letters`; ValueError names the first unknown letter."""
    out = np.empty(len(text), dtype=np.uint8)
    for i, ch in enumerate(text):
        code = LETTERS.find(ch)
        if code < 0:
            raise ValueError(f"evidence[{i}]: expected one of {LETTERS!r}, got {ch!r}")
        out[i] = code
    return out
