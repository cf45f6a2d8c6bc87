"""Making a calibration: board detection, intrinsics, multi-camera bundle adjustment, the world
frame (floor board or people's feet), refinement from people, and time offsets between cameras."""
