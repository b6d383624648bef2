"""calibration: what we measure about a real setup.

Camera intrinsics (OpenCV chessboard), camera-to-robot extrinsics (PnP over a marker carried by
the end effector), target localisation with a filterpy Kalman tracker, and kinematic calibration
(link-length scale factors from observed end-effector positions). Results are versioned files
(`calibration.files`). May use `robots` and `hal`; never `policies` or `reach_stack`.
"""
