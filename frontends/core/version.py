"""The version of tagsmooth and of the libraries a result depends on (for outputs and run keys)."""
from __future__ import annotations

import platform
from importlib import metadata

DEPENDENCIES = ("tagsmooth", "gtsam", "numpy", "opencv-python-headless", "scipy")


def tagsmooth_version() -> str:
    try:
        return metadata.version("tagsmooth")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def versions(packages=DEPENDENCIES) -> dict:
    """{"python": ..., package: version} for the installed ones."""
    out = {"python": platform.python_version()}
    for pkg in packages:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out
