"""The walk's fast path for runs of small numeric siblings (frontends/logs/matruns.py) changes
nothing but the time: on valid course logs and on thousands of corruptions of their element
headers (where the fast path looks), the walk with it gives what the walk without it gives --
the same names and image, or the same refusal, word for word."""
import struct
import zlib

import numpy as np
import pytest
import scipy.io

from frontends.core.errors import FlightError
from frontends.logs import matfile
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.studentdata import studentdata_dict
from frontends.sim.trajectory import figure_eight

WANTED = ["data", "vicon", "time"]


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A course log with images and its quirks (RGB, a float image, an empty packet, a 3-D
    array, a char field), plain and compressed."""
    d = tmp_path_factory.mktemp("runs")
    fl = simulate(figure_eight(duration=0.5), opts=SimOptions(images=True, seed=5)).subset(range(12))
    sd = studentdata_dict(fl)
    data = sd["data"]
    data["img"][0, 1] = np.repeat(fl.images[1][:, :, None], 3, axis=2)
    data["img"][0, 2] = fl.images[2] / 255.0
    for f in ("id", "p0", "p1", "p2", "p3", "p4", "img"):
        data[f][0, 3] = np.zeros((0, 0))
    data["t"][0, 5] = np.array([[data["t"][0, 5]]], np.float32)
    data["rpy"][0, 6] = np.zeros((3, 1, 1))
    data["acc"][0, 7] = "text"
    out = {}
    for name, z in (("plain", False), ("z", True)):
        out[name] = d / f"{name}.mat"
        scipy.io.savemat(out[name], sd, do_compression=z)
    return out


def _outcome(path, fast: bool):
    old = matfile._RUN_MIN
    matfile._RUN_MIN = 8 if fast else 10**18
    try:
        names, image = matfile._walk_file(path, "<", wanted=WANTED, keep=True)
        return "ok", names, None if image is None else image.getvalue()
    except FlightError as e:
        return "refused", str(e)
    except Exception as e:          # anything else would escape the walk: the same either way
        return "raised", type(e).__name__, str(e)
    finally:
        matfile._RUN_MIN = old


def _headers(raw: bytes) -> list:
    """Byte offsets of every miMATRIX element's tag in a plain MAT image (nested ones included)."""
    out = []
    unpack = struct.Struct("<II").unpack_from

    def walk(pos, end):
        while pos + 8 <= end:
            typ, nb = unpack(raw, pos)
            if typ != 14:
                return
            out.append(pos)
            # after the flags (16), dims (8 + padded) and name: fields of a struct, if any
            p = pos + 8 + 16
            nd = unpack(raw, p)[1]
            p += 8 + nd + (-nd % 8)
            t, nn = unpack(raw, p)
            p += 8 if t >> 16 else 8 + nn + (-nn % 8)
            cls = raw[pos + 16]
            if cls == 2:                   # a struct: its field name length (small or not), names, fields
                p += 8 if unpack(raw, p)[0] >> 16 else 16
                nb2 = unpack(raw, p)[1]
                walk(p + 8 + nb2 + (-nb2 % 8), pos + 8 + nb)
            pos += 8 + nb
    walk(128, len(raw))
    return out


def test_the_fast_path_is_taken_and_agrees_on_valid_logs(logs):
    for path in logs.values():
        assert _outcome(path, True) == _outcome(path, False)
        assert _outcome(path, True)[0] == "ok"
    calls = []
    real = matfile.numeric_run
    try:
        matfile.numeric_run = lambda *a: calls.append(real(*a)[0]) or real(*a)
        matfile._walk_file(logs["plain"], "<", wanted=WANTED)
    finally:
        matfile.numeric_run = real
    assert sum(calls) > 100          # most of the 12 x 12 fields went through it


def _corruptions(raw: bytes, seed: int, n: int):
    rng = np.random.default_rng(seed)
    heads = _headers(raw)
    assert len(heads) > 140          # data, its 12 x 12 fields, vicon, time
    for _ in range(n):
        b = bytearray(raw)
        for _ in range(rng.integers(1, 4)):
            at = int(rng.choice(heads)) + int(rng.integers(0, 64))
            if at >= len(b):
                continue
            kind = rng.integers(0, 3)
            if kind == 0:
                b[at] = int(rng.integers(0, 256))
            elif kind == 1:
                b[at] ^= 1 << int(rng.integers(0, 8))
            else:                                    # a whole word: 0, -1, a size off by a little
                word = at & ~3
                v = struct.unpack_from("<I", b, word)[0]
                new = [0, 0xFFFFFFFF, v + 8, max(v - 8, 0), v + 1, 1 << 31][int(rng.integers(0, 6))]
                struct.pack_into("<I", b, word, new & 0xFFFFFFFF)
        yield bytes(b)


@pytest.mark.parametrize("seed", range(4))
def test_corrupt_headers_get_the_same_answer_with_and_without_it(logs, tmp_path, seed):
    raw = logs["plain"].read_bytes()
    seen = set()
    for i, b in enumerate(_corruptions(raw, seed, 300)):
        p = tmp_path / f"c{i % 4}.mat"
        p.write_bytes(b)
        fast, slow = _outcome(p, True), _outcome(p, False)
        assert fast == slow, i
        seen.add(fast[0])
    assert "refused" in seen                       # the corruptions reach what the walk refuses


@pytest.mark.slow
def test_corrupt_headers_inside_a_compressed_variable(logs, tmp_path):
    """The same corruptions of the inflated 'data' (a bytearray the walk grows as it inflates),
    recompressed."""
    plain = logs["plain"].read_bytes()
    typ, nb = struct.unpack_from("<II", plain, 128)
    assert typ == 14
    elem = plain[128:136 + nb]
    rest = plain[136 + nb:]
    for i, b in enumerate(_corruptions(plain[:128] + elem, 7, 100)):
        blob = zlib.compress(b[128:], 1)
        p = tmp_path / f"z{i % 4}.mat"
        p.write_bytes(b[:128] + struct.pack("<II", 15, len(blob)) + blob + rest)
        assert _outcome(p, True) == _outcome(p, False), i
