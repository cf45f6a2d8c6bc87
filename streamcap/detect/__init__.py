"""The built-in multi-person whole-body 2D detector (docs/DETECTOR.md).

`streamcap.detect.detector.WholeBodyDetector` (state: interpreters, followed people) runs the
MediaPipe TFLite models; `blazepose` holds their pure decode geometry, `face` the face-mesh to
iBUG-68 map, `models` the install-time extraction of the model files, `evaluate` the comparison
with another detector's keypoints. This package imports nothing heavy so that `python -m
streamcap.detect.models` runs on a fresh install.
"""
