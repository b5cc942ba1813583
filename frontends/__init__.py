"""Frontends: raw sensor data -> measurements (numpy + OpenCV; no estimator code).

Modules:
    geometry      rotations, Euler conversions, SE(3) helpers
    calib         camera model, camera-IMU extrinsics, AprilTag mat layout
    measurements  frozen measurement values (TagPose, Twist, ImuSamples, Frame)
    flight        the Flight container (packets, truth, calibration)
    trajectory    smooth analytic trajectories (truth for simulation and tests)
    config        the one configuration of the pipeline, unknown keys rejected
"""

class FlightError(ValueError):
    """Bad input: the message is one line naming the file, the packet or key, and the problem."""
