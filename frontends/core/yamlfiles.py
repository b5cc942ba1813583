"""YAML files of the field (Kalibr, EuRoC/ASL, TagSLAM), read strictly, with one-line errors.

Quirks handled:
- OpenCV FileStorage headers: a first line ``%YAML:1.0`` (not valid YAML 1.1: PyYAML stops on the
  colon) is dropped; ``!!opencv-matrix`` tags (``{rows, cols, dt, data}``) load as plain maps.
- ``yaml.safe_load`` semantics only (no object construction from a file); files are regular and
  small (``frontends.core.files.read_text``).

Every error is one line ``<file>: <key path>: <problem>`` of the caller's ``error`` class
(ConfigError for calibration and board files, FlightError for a log's own files).
"""
from __future__ import annotations

import difflib

import numpy as np
import yaml

from frontends.core.errors import ConfigError
from frontends.core.files import read_text

__all__ = ["load_yaml", "check_keys", "need", "as_floats", "as_float", "as_int", "as_matrix", "check_rigid",
           "dump_yaml", "join"]

MAX_YAML_BYTES = 8 * 2**20


class _Loader(yaml.SafeLoader):
    """SafeLoader that also accepts OpenCV's ``!!opencv-matrix`` (and any other unknown tag) as
    the plain map, list or scalar it tags."""


def _unknown_tag(loader, suffix, node):
    if isinstance(node, yaml.MappingNode):
        return loader.construct_mapping(node, deep=True)
    if isinstance(node, yaml.SequenceNode):
        return loader.construct_sequence(node, deep=True)
    return loader.construct_scalar(node)


_Loader.add_multi_constructor("tag:yaml.org,2002:opencv-", _unknown_tag)
_Loader.add_multi_constructor("!", _unknown_tag)


def load_yaml(path, what: str = "YAML file", error=ConfigError) -> dict:
    """A YAML mapping from a file; a missing file, a parse error (with its line) or a top level
    that is not a mapping is a one-line ``error`` naming the file."""
    text = read_text(path, what, error, MAX_YAML_BYTES)
    text = text.lstrip("\ufeff")
    lines = text.splitlines()
    if lines and lines[0].strip().startswith("%YAML:"):
        text = "\n".join([""] + lines[1:])        # keeps the line numbers of later errors right
    try:
        data = yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "file"
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise error(f"{path}: {where}: not valid YAML ({problem})") from None
    except RecursionError:
        raise error(f"{path}: file: nested too deep") from None
    if not isinstance(data, dict):
        raise error(f"{path}: file: expected a YAML mapping at the top level, got {type(data).__name__}")
    return data


def join(where: str, key) -> str:
    return f"{where}.{key}" if where else str(key)


def check_keys(d, allowed, where: str, path, error=ConfigError) -> None:
    """Reject keys outside ``allowed`` by name, with the close known one when there is one."""
    if not isinstance(d, dict):
        raise error(f"{path}: {where or 'file'}: expected a mapping, got {type(d).__name__}")
    unknown = [k for k in d if k not in allowed]
    if unknown:
        k = unknown[0]
        close = difflib.get_close_matches(str(k), [str(a) for a in allowed], n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(sorted(map(str, allowed)))})"
        raise error(f"{path}: {join(where, k)}: unknown key{hint}")


def need(d: dict, key: str, where: str, path, error=ConfigError):
    if key not in d:
        raise error(f"{path}: {join(where, key)}: missing")
    return d[key]


def as_floats(v, n, where: str, path, error=ConfigError) -> np.ndarray:
    """A list of n finite numbers (n None: any length)."""
    if isinstance(v, (str, bytes, dict)) or np.ndim(v) == 0:
        raise error(f"{path}: {where}: expected a list of {'' if n is None else f'{n} '}numbers, got {v!r}")
    try:
        a = np.asarray(v, dtype=float).ravel()
    except (TypeError, ValueError):
        raise error(f"{path}: {where}: expected a list of numbers, got {v!r}") from None
    if any(isinstance(x, bool) for x in np.asarray(v, dtype=object).ravel()):
        raise error(f"{path}: {where}: expected numbers, got true/false")
    if n is not None and a.size != n:
        raise error(f"{path}: {where}: expected {n} numbers, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise error(f"{path}: {where}: values must be finite")
    return a


def as_float(v, where: str, path, error=ConfigError) -> float:
    """One finite number (YAML ints and floats; not booleans, not strings)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise error(f"{path}: {where}: expected a finite number, got {v!r}")
    return float(v)


def as_int(v, where: str, path, lo: int, hi: int, error=ConfigError) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise error(f"{path}: {where}: expected an integer in [{lo}, {hi}], got {v!r}")
    return int(v)


def as_matrix(v, where: str, path, shape=(4, 4), error=ConfigError) -> np.ndarray:
    """A matrix given as nested rows (Kalibr) or as ``{rows, cols, data}`` (EuRoC / OpenCV)."""
    if isinstance(v, dict):
        check_keys(v, {"rows", "cols", "data", "dt"}, where, path, error)
        rows, cols = need(v, "rows", where, path, error), need(v, "cols", where, path, error)
        if (rows, cols) != shape:
            raise error(f"{path}: {where}: rows x cols is {rows} x {cols}, expected {shape[0]} x {shape[1]}")
        data = as_floats(need(v, "data", where, path, error), shape[0] * shape[1], join(where, "data"), path, error)
        return data.reshape(shape)
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise error(f"{path}: {where}: expected a {shape[0]}x{shape[1]} matrix") from None
    if a.shape != shape:
        raise error(f"{path}: {where}: expected a {shape[0]}x{shape[1]} matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise error(f"{path}: {where}: values must be finite")
    return a


def check_rigid(T: np.ndarray, where: str, path, error=ConfigError, tol: float = 1e-6) -> np.ndarray:
    """A 4x4 rigid transform: orthonormal rotation with det +1, last row [0 0 0 1]. Calibration
    files print ~12 digits, so the tolerance is loose enough for them and tight enough to catch a
    transposed-and-scaled or mistyped matrix. The rotation is re-orthonormalised (SVD)."""
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise error(f"{path}: {where}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > tol or np.linalg.det(R) < 0:
        raise error(f"{path}: {where}: rotation part is not a rotation (|R R^T - I| = {err:.2g}, "
                    f"det {np.linalg.det(R):.3f})")
    if np.abs(T[:3, 3]).max() > 10.0:
        raise error(f"{path}: {where}: translation {T[:3, 3].tolist()} m is not a sensor mount (> 10 m)")
    U, _, Vt = np.linalg.svd(R)
    out = T.copy()
    out[:3, :3] = U @ Vt
    return out


def dump_yaml(data: dict, header: str = "") -> str:
    """YAML text in the flow style the field's files use for short lists (``[fu, fv, pu, pv]``)."""
    text = yaml.safe_dump(data, default_flow_style=None, sort_keys=False, width=2**31 - 1)
    return (header + "\n" if header else "") + text
