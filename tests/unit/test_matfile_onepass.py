"""The MAT reader in one pass (frontends.logs.matfile._walk_file): a compressed variable is inflated
once, by the walk that checks it, and scipy reads the inflated image -- nothing compressed left in
it, nothing it was not asked for -- with the same result as reading the file; an uncompressed file
is read by path (no copy); a corrupt stream is walked as far as it inflates before scipy sees it."""
import struct

import numpy as np
import pytest
import scipy.io

from frontends.core.errors import FlightError
from frontends.logs.matfile import _loadmat, _walk_file, mat_variables


def _elements(buf: bytes):
    """(type, nbytes) of the top-level elements of a MAT v5 image."""
    out, off = [], 128
    while off + 8 <= len(buf):
        typ, nb = struct.unpack("<II", buf[off:off + 8])
        out.append((typ, nb))
        off += 8 + nb
    return out


@pytest.fixture(scope="module")
def mats(tmp_path_factory):
    d = tmp_path_factory.mktemp("mat")
    rng = np.random.default_rng(0)
    content = {"data": rng.normal(size=(40, 30)), "time": np.arange(50.0), "unused": rng.normal(size=(200, 200)),
               "img": rng.integers(0, 255, (24, 37), dtype=np.uint8)}
    scipy.io.savemat(d / "z.mat", content, do_compression=True)
    scipy.io.savemat(d / "plain.mat", content, do_compression=False)
    return d, content


def test_compressed_variables_are_inflated_once_into_what_scipy_reads(mats):
    d, content = mats
    names, image = _walk_file(d / "z.mat", "<", wanted=["data", "img"], keep=True)
    assert names == list(content)
    raw = image.getvalue()
    kinds = _elements(raw)
    assert [t for t, _ in kinds] == [14, 14]                     # two miMATRIX, inflated; nothing else
    a = scipy.io.loadmat(image)
    b = scipy.io.loadmat(d / "z.mat", variable_names=["data", "img"])
    assert set(k for k in a if not k.startswith("__")) == {"data", "img"}
    for k in ("data", "img"):
        np.testing.assert_array_equal(a[k], b[k])
    m = _loadmat(d / "z.mat", variables=["data", "time", "img"])
    np.testing.assert_array_equal(m["time"], content["time"])
    assert "unused" not in m


def test_an_uncompressed_file_goes_to_scipy_by_path(mats):
    d, content = mats
    names, image = _walk_file(d / "plain.mat", "<", wanted=["data"], keep=True)
    assert names == list(content) and image is None
    assert mat_variables(d / "plain.mat") == list(content) == mat_variables(d / "z.mat")


def test_a_corrupt_stream_is_walked_before_scipy_reads_it(mats, tmp_path):
    """A header inside the compressed 'data' made to claim a 1e6 x 1e6 array: the walk of the
    inflated bytes refuses it, though the stream's checksum no longer matches."""
    import zlib
    d, _ = mats
    raw = (d / "z.mat").read_bytes()
    typ, nb = struct.unpack("<II", raw[128:136])
    assert typ == 15
    inner = bytearray(zlib.decompress(raw[136:136 + nb]))
    inner[8 + 16 + 8:8 + 16 + 16] = struct.pack("<ii", 10**6, 10**6)     # the dims of 'data'
    blob = zlib.compress(bytes(inner))
    bad = bytearray(raw[:128] + struct.pack("<II", 15, len(blob)) + blob + raw[136 + nb:])
    bad[136 + len(blob) - 1] ^= 0xFF                                     # and a wrong checksum
    p = tmp_path / "bad.mat"
    p.write_bytes(bytes(bad))
    with pytest.raises(FlightError, match=r"data: header claims a 1000000x1000000 array"):
        _loadmat(p, variables=["data"])
