"""graph: measurements -> estimates (GTSAM smoother, classic EKF) and their comparison."""
