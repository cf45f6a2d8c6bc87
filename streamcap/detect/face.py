"""The 68 iBUG face points (wholebody135's face) as points of MediaPipe's 468-point face mesh.

One mesh vertex per iBUG point, chosen on the canonical face model (mirror pairs use mirror
vertices): jaw 0-16 from the subject's right ear to the left, brows 17-26, nose 27-35, eyes
36-47 (corners and two points per lid), outer lips 48-59, inner lips 60-67.
"""

import numpy as np

FACE68_FROM_MESH = np.array([
    127, 234, 93, 132, 58, 172, 150, 176, 152, 400, 379, 397, 288, 361, 323, 454, 356,  # jaw
    70, 63, 105, 66, 107,  # right brow, outer -> inner
    336, 296, 334, 293, 300,  # left brow, inner -> outer
    168, 197, 5, 4,  # nose bridge -> tip
    98, 97, 2, 326, 327,  # nose base, right -> left
    33, 160, 158, 133, 153, 144,  # right eye: outer corner, upper lid, inner corner, lower lid
    362, 385, 387, 263, 373, 380,  # left eye: inner corner, upper lid, outer corner, lower lid
    61, 40, 37, 0, 267, 270, 291, 321, 314, 17, 84, 91,  # outer lips from the right corner
    78, 81, 13, 311, 308, 402, 14, 178,  # inner lips from the right corner
])
assert FACE68_FROM_MESH.shape == (68,)
