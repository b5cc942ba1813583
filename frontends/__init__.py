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
    """Bad input: the message is one line naming the file, the packet or key, and the problem.

    Text quoted from a broken file (a field name with a newline byte in it, say) cannot break the
    line: characters that do not print are written as their escapes (``\\n``, ``\\x00``)."""

    def __init__(self, message: str = "", *args):
        text = str(message)
        if not text.isprintable():
            text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
        super().__init__(text, *args)
