import subprocess
import sys

import streamcap
from streamcap.keypoints import NAMES, index


def test_cli_version_matches_package():
    out = subprocess.run(
        [sys.executable, "-m", "streamcap.cli", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"streamcap {streamcap.__version__}"


def test_wholebody135_parts_are_where_design_says():
    assert len(NAMES) == 135
    assert index("left_hand_wrist") == 25 and index("right_hand_wrist") == 46
    assert index("face_00") == 67 and index("face_67") == 134
