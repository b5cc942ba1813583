"""Self-calibration (issue 14): the camera mount ``T_body_cam`` and the time offsets, estimated by
every estimator from the same plan.

- ``models``: the measurement models with the calibration and their Jacobians (numpy, batched);
- ``fast``: single-frame SE(3) forms for the per-frame paths;
- ``plan``: what a run estimates, with which priors, how the estimate is reported and applied;
- ``startup``: the start-up offsets by cross-correlation, and the IMU re-cut with them.

The estimators: ``graph.estimators.smoother.calibrated`` (offline), ``graph.estimators.ekf.calibrated``
(the EKF's augmented state) and the online smoother's calibration.
"""
