"""streamcap: streaming multi-person full-body (SMPL-X) markerless motion capture."""

__version__ = "0.1.0"
