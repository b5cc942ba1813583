"""Settings: dataclass sections whose fields declare their range, read from TOML or dicts with
unknown keys and impossible values rejected by name.

A field is declared with ``setting(default, lo, hi)``: the type comes from the default (bool,
int, float, str, tuple), the range is what the algorithm can do in bounded time and memory (an
iteration cap of 1e9 or a KLT window of a metre of pixels are refused, not attempted), and
``choices`` lists the allowed strings. ``section_from_dict`` builds a section from a table and
``check_section`` checks one built in code; both raise ConfigError naming ``where.key``.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import field

from frontends.core.errors import ConfigError
from frontends.core.files import read_text

MAX_SETTINGS_BYTES = 1 * 2**20


def setting(default, lo=None, hi=None, *, lo_open: bool = False, choices=None, item_range=None, unit: str = ""):
    """A dataclass field with its range: ``lo <= value <= hi`` (``lo < value`` with lo_open),
    ``value in choices`` for strings, every item within ``item_range`` for tuples."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices, "item_range": item_range, "unit": unit}
    if isinstance(default, (list, tuple)):
        d = tuple(default)
        return field(default_factory=lambda: d, metadata=meta)
    return field(default=default, metadata=meta)


def check_keys(d: dict, allowed, where: str) -> None:
    unknown = sorted(str(k) for k in set(d) - set(allowed))
    if unknown:
        shown = unknown[0] if len(unknown[0]) <= 60 else unknown[0][:57] + "..."
        more = f" and {len(unknown) - 1} more" if len(unknown) > 1 else ""
        raise ConfigError(f"{where}: unknown key {shown!r}{more} (allowed: {', '.join(sorted(allowed))})")


def _kind(v) -> str:
    return "true or false" if isinstance(v, bool) else "an integer" if isinstance(v, int) else \
        "a number" if isinstance(v, float) else "a string" if isinstance(v, str) else type(v).__name__


def _convert(value, default, where: str):
    """value with the type of ``default``, or ConfigError."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: must be true or false, got {value!r}")
        return value
    if isinstance(default, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: must be {_kind(default)}, got {_short(value)}")
        if isinstance(default, int):
            if not (math.isfinite(value) and float(value).is_integer()):
                raise ConfigError(f"{where}: must be an integer, got {value!r}")
            return int(value)
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: must be a string, got {_short(value)}")
        return value
    if isinstance(default, tuple):
        if not (isinstance(value, (list, tuple)) and len(value) == len(default)):
            raise ConfigError(f"{where}: must be a list like {list(default)!r}, got {_short(value)}")
        return tuple(_convert(v, d, where) for v, d in zip(value, default))
    return value


def _short(v) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def check_value(value, f: dataclasses.Field, where: str) -> None:
    m = f.metadata
    if not m:
        return
    items = value if isinstance(value, tuple) else (value,)
    for v in items:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            lo, hi = m.get("item_range") or (m.get("lo"), m.get("hi"))
            if not math.isfinite(v):
                raise ConfigError(f"{where}: must be finite, got {v!r}")
            if lo is not None and (v <= lo if m.get("lo_open") else v < lo):
                raise ConfigError(f"{where}: must be {'>' if m.get('lo_open') else '>='} {lo:g}, got {v!r}")
            if hi is not None and v > hi:
                raise ConfigError(f"{where}: must be <= {hi:g}, got {v!r}")
    if m.get("choices") is not None and value not in m["choices"]:
        raise ConfigError(f"{where}: must be one of {', '.join(map(repr, m['choices']))}, got {_short(value)}")


def section_from_dict(typ, d, where: str):
    """A section dataclass from a table: keys checked, types converted, ranges checked."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: must be a table, got {_short(d)}")
    fields = {f.name: f for f in dataclasses.fields(typ)}
    check_keys(d, fields, where)
    base = typ()
    out = {k: _convert(v, getattr(base, k), f"{where}.{k}") for k, v in d.items()}
    obj = typ(**out)
    check_section(obj, where)
    return obj


def check_section(obj, where: str) -> None:
    for f in dataclasses.fields(obj):
        check_value(getattr(obj, f.name), f, f"{where}.{f.name}")


def changed(obj, base=None) -> dict:
    """The fields of a (nested) settings dataclass that differ from their defaults."""
    base = type(obj)() if base is None else base
    out = {}
    for f in dataclasses.fields(obj):
        a, b = getattr(obj, f.name), getattr(base, f.name)
        if dataclasses.is_dataclass(a) and not isinstance(a, type):
            sub = changed(a, b)
            if sub:
                out[f.name] = sub
        elif a != b:
            out[f.name] = list(a) if isinstance(a, tuple) else a
    return out


def load_toml(path, what: str = "configuration") -> dict:
    """A TOML settings file as a dict: a regular file of at most 1 MiB (ConfigError otherwise)."""
    text = read_text(path, what, ConfigError, MAX_SETTINGS_BYTES)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except RecursionError:
        raise ConfigError(f"{path}: tables or arrays nested too deep") from None
