"""3D pose: the camera pose from the pad, and the instruments' tip estimators."""
