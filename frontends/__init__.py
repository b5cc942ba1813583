"""Frontends: raw sensor data -> measurements (numpy + OpenCV; no estimator code)."""
