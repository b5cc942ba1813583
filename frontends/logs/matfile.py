"""MAT v5 files: loading with the course options, and a walk over the array headers that
refuses what scipy's reader cannot read safely, before it reads anything.
"""
from __future__ import annotations

from pathlib import Path

import scipy.io

from frontends.core.errors import FlightError
from frontends.core.files import check_regular

MAX_LOAD_BYTES = 16 * 2**30   # refuse own-format files whose arrays claim more than this


# ---------------------------------------------------------------------------------------------
# MAT loading
# ---------------------------------------------------------------------------------------------
def _head(path: Path, n: int = 1024) -> bytes:
    check_regular(path, "file", FlightError)       # a FIFO would hang, /dev/zero fill the memory
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except FileNotFoundError:
        raise FlightError(f"{path}: file: no such file") from None
    except IsADirectoryError:
        raise FlightError(f"{path}: file: is a directory, not a flight log") from None
    except OSError as e:
        raise FlightError(f"{path}: file: cannot read: {e.strerror or e}") from None


def _one_line(e: BaseException) -> str:
    s = str(e).strip().splitlines()
    return (s[0] if s else type(e).__name__)[:200]


def mat_variables(path: Path, head: bytes | None = None) -> list:
    """The names of a MAT file's top-level variables, from their headers (nothing decompressed
    beyond them); FlightError for files that are not MAT v5."""
    head = _magic(path, head)
    return _check_mat_sizes(path, "<" if head[126:128] == b"IM" else ">", wanted=())


def _magic(path: Path, head: bytes | None) -> bytes:
    head = _head(path) if head is None else head
    if len(head) >= 520 and head[512:520] == b"\x89HDF\r\n\x1a\n":
        raise FlightError(f"{path}: file: MATLAB v7.3 (HDF5) files are not supported; save it with -v7")
    if len(head) < 128 or head[126:128] not in (b"IM", b"MI"):
        raise FlightError(f"{path}: file: not a MATLAB v5 MAT file (no MAT header)")
    return head


def _loadmat(path: Path, head: bytes | None = None, variables=None) -> dict:
    """scipy.io.loadmat with the course options, or a one-line FlightError. ``variables``: the
    ones to load (None: all); only they are checked and decompressed."""
    head = _magic(path, head)
    names = _check_mat_sizes(path, "<" if head[126:128] == b"IM" else ">", wanted=variables)
    if variables is not None:
        variables = [v for v in variables if v in names]
    try:
        return scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False, variable_names=variables)
    except Exception as e:  # scipy raises many types on corrupt input; all mean the same here
        key = _broken_variable(path)
        where = f"variable {key!r}" if key else "file"
        raise FlightError(f"{path}: {where}: cannot read (truncated or corrupt file?): {_one_line(e)}") from None


# MAT v5 element and array-class codes (MATLAB "MAT-File Format", tables 1-1 and 1-3)
_MI_INT8, _MI_INT32, _MI_UINT32, _MI_MATRIX, _MI_COMPRESSED = 1, 5, 6, 14, 15


_MI_SIZE = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 9: 8, 12: 8, 13: 8}   # numeric element types


_MI_TEXT = {16, 17, 18}                                                     # miUTF8/16/32 (char only)


_MX_CELL, _MX_STRUCT, _MX_OBJECT, _MX_CHAR, _MX_SPARSE = 1, 2, 3, 4, 5      # 6..15: numeric classes


class _MatStream:
    """Sequential reader over a MAT element stream (raw or zlib-inflated), that can skip
    without keeping the bytes: the structure check below never holds more than one chunk."""

    def __init__(self, f, nbytes: int, compressed: bool):
        import zlib
        self.f, self.left, self.pos, self.buf = f, nbytes, 0, bytearray()
        self.z = zlib.decompressobj() if compressed else None

    def _fill(self, n: int) -> None:
        while len(self.buf) < n:
            if self.z is not None and self.z.unconsumed_tail:
                chunk = self.z.unconsumed_tail
            else:
                if self.left <= 0:
                    raise EOFError("element ends early")
                chunk = self.f.read(min(self.left, 1 << 16))
                if not chunk:
                    raise EOFError("file ends early")
                self.left -= len(chunk)
            self.buf += self.z.decompress(chunk, 1 << 20) if self.z is not None else chunk

    def read(self, n: int) -> bytes:
        self._fill(n)
        out = bytes(self.buf[:n])
        del self.buf[:n]
        self.pos += n
        return out

    def skip(self, n: int) -> None:
        while n > 0:
            k = min(n, 1 << 20)
            self._fill(k)
            del self.buf[:k]
            self.pos += k
            n -= k


MAX_NESTING = 32            # cells / structs nested deeper than this: refused before scipy recurses into them


class _Skip(Exception):
    """A top-level variable the reader does not use: not walked (nor decompressed) further."""


def _check_mat_sizes(path: Path, bo: str, wanted=None) -> list:
    """Walk the array headers of a MAT v5 file (nested structs and cells included) before scipy
    reads it, and refuse what scipy cannot read safely:

    - headers claiming more elements than their bytes can hold: scipy makes
      ``np.empty(dims, object)`` for cell and struct arrays from the header alone (a 200-byte
      file claiming a 25000x20000 cell array costs 4 GB and 4 s before it fails). Each
      cell/struct element needs at least an 8-byte tag, each numeric element its bytes;
    - numeric data of a wrong element type, size or count, a complex flag without its
      imaginary part, unknown array classes: scipy 1.17 reads past the element and crashes the
      process (a segmentation fault, found by the byte-flip property test).

    - cells and structs nested deeper than MAX_NESTING: scipy's reader recurses once per level
      and crashes the process at ~30,000 (a 1.4 MB file).

    Only the top-level variables named in ``wanted`` are walked (None: all); the others are
    skipped without decompressing them (an unused 3 GiB compressed variable costs nothing).
    Returns the names of all top-level variables seen. Short or truncated files are left to
    scipy, which reports them."""
    import struct as st

    def bad(name, what):
        raise FlightError(f"{path}: {name}: {what}: corrupt file, refused before reading it")

    def head(s, end, name):
        """(type, nbytes, inline bytes or None) of the next element, checked to end by ``end``."""
        tag = s.read(8)
        typ, nb = st.unpack(bo + "II", tag)
        if typ >> 16:                              # small data element: its bytes in the tag
            typ, nb, inline = typ & 0xFFFF, typ >> 16, tag[4:4 + (typ >> 16)]
            if nb > 4:
                bad(name, "small data element longer than 4 bytes")
        else:
            inline = None
            if s.pos + nb > end:
                bad(name, f"a data element of {nb} bytes runs past its array")
        return typ, nb, inline

    def payload(s, nb, inline):
        if inline is not None:
            return inline
        data = s.read(nb)
        s.skip(-nb % 8)
        return data

    def matrix(s, nbytes, name, depth=0):
        if nbytes == 0:
            return                                 # an empty cell / struct-field element
        if depth > MAX_NESTING:
            raise FlightError(f"{path}: {name}: cells or structs nested more than {MAX_NESTING} levels deep: "
                              "corrupt file, refused before reading it")
        end = s.pos + nbytes
        typ, nb, inl = head(s, end, name)
        flags = payload(s, nb, inl)
        if typ != _MI_UINT32 or len(flags) != 8:
            bad(name, "array flags missing")
        word = st.unpack(bo + "I", flags[:4])[0]
        cls, is_complex = word & 0xFF, bool(word & 0x800)
        typ, nb, inl = head(s, end, name)
        dims_raw = payload(s, nb, inl)
        if typ != _MI_INT32 or len(dims_raw) < 8 or len(dims_raw) % 4:
            bad(name, "array dimensions missing")
        dims = st.unpack(bo + f"{len(dims_raw) // 4}i", dims_raw)
        typ, nb, inl = head(s, end, name)
        vname = payload(s, nb, inl)
        if typ != _MI_INT8:
            bad(name, "array name missing")
        if depth == 0:
            names.append(vname.decode("latin-1", "replace"))
            if wanted is not None and names[-1] not in wanted:
                raise _Skip
            if nbytes > MAX_LOAD_BYTES:
                raise FlightError(f"{path}: {names[-1]}: claims {nbytes} bytes (more than "
                                  f"{MAX_LOAD_BYTES / 2**30:.0f} GiB): refused before reading it")
            if top["claimed"] > top["held"]:
                raise FlightError(f"{path}: variable {names[-1]!r}: cannot read (truncated or corrupt file?): it "
                                  f"claims {top['claimed']} bytes, the file holds {top['held']} after its header")
        name = name or vname.decode("latin-1", "replace") or "?"
        n = 1
        for d in dims:
            n *= d
        shape = "x".join(map(str, dims))
        if any(d < 0 for d in dims) or (cls != _MX_SPARSE and n > end - s.pos):
            raise FlightError(f"{path}: {name}: header claims a {shape} array ({n} elements) in {nbytes} "
                              "bytes: corrupt file, refused before allocating it")
        if cls == _MX_CHAR or 6 <= cls <= 15:
            for part in ("real", "imaginary")[: 1 + is_complex]:
                typ, nb, inl = head(s, end, name)
                if typ in _MI_SIZE:
                    if nb != n * _MI_SIZE[typ]:
                        bad(name, f"{part} part of a {shape} array holds {nb} bytes of {_MI_SIZE[typ]}-byte values")
                elif not (cls == _MX_CHAR and typ in _MI_TEXT):
                    bad(name, f"{part} part of element type {typ}")
                if inl is None:
                    s.skip(nb + (-nb % 8))
        elif cls in (_MX_CELL, _MX_STRUCT, _MX_OBJECT):
            nfields = 1
            if cls != _MX_CELL:
                if cls == _MX_OBJECT:
                    payload(s, *head(s, end, name)[1:])        # class name
                typ, nb, inl = head(s, end, name)
                fl = payload(s, nb, inl)
                typ2, nb2, inl2 = head(s, end, name)
                fnames = payload(s, nb2, inl2)
                if typ != _MI_INT32 or len(fl) != 4 or typ2 != _MI_INT8:
                    bad(name, "struct field names missing")
                flen = st.unpack(bo + "i", fl)[0]
                if flen <= 0 or len(fnames) % flen:
                    bad(name, f"struct field names of length {flen} in {len(fnames)} bytes")
                nfields = len(fnames) // flen
            if n * nfields * 8 > end - s.pos:
                raise FlightError(f"{path}: {name}: header claims {n} x {nfields} cell/struct elements in "
                                  f"{end - s.pos} bytes: corrupt file, refused before allocating it")
            for _ in range(n * nfields):
                typ, nb, inl = head(s, end, name)
                if typ != _MI_MATRIX or inl is not None:
                    bad(name, f"cell or struct element of type {typ}")
                matrix(s, nb, name, depth + 1)
        elif cls != _MX_SPARSE:
            bad(name, f"array class {cls} is not supported")
        if s.pos < end:
            s.skip(end - s.pos)

    names: list = []        # top-level variable names, as the walk meets them
    top = {"claimed": 0, "held": 0}   # bytes the current top-level element claims, and the file holds
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            f.seek(128)
            while f.tell() + 8 <= size:
                typ, nb = st.unpack(bo + "II", f.read(8))
                nxt = f.tell() + nb
                if typ in (_MI_MATRIX, _MI_COMPRESSED):
                    top["claimed"], top["held"] = nb, size - f.tell()
                    s = _MatStream(f, min(nb, size - f.tell()), typ == _MI_COMPRESSED)
                    try:
                        if typ == _MI_COMPRESSED:
                            ityp, inb = st.unpack(bo + "II", s.read(8))
                            if ityp != _MI_MATRIX:
                                return names
                            top["claimed"] = top["held"] = 0       # inflated sizes: checked by the walk
                            matrix(s, inb, None)
                        else:
                            matrix(s, nb, None)
                    except _Skip:
                        pass
                f.seek(nxt)
    except FlightError:
        raise
    except Exception:        # short, truncated or odd files: scipy gives the reading error
        return names
    return names


def _broken_variable(path: Path):
    """Name of the first variable that fails to load (error path only)."""
    try:
        names = [w[0] for w in scipy.io.whosmat(path)]
    except Exception:
        return None
    for name in names:
        try:
            scipy.io.loadmat(path, variable_names=[name])
        except Exception:
            return name
    return None
