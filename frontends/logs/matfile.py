"""MAT v5 files: loading with the course options, and a walk over the array headers that
refuses what scipy's reader cannot read safely, before it reads anything (and inflates the
compressed variables it walks, once, for scipy to read).
"""
from __future__ import annotations

from pathlib import Path

import scipy.io

from frontends.core.errors import FlightError
from frontends.core.files import check_regular
from frontends.core.progress import tick
from frontends.logs.matruns import numeric_run, size_table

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
    ones to load (None: all); only they are checked and decompressed, each once (``_walk_file``).
    Progress (``frontends.core.progress.tick``): bytes of the file walked."""
    head = _magic(path, head)
    names, image = _walk_file(path, "<" if head[126:128] == b"IM" else ">", wanted=variables, keep=True,
                              progress=tick)
    if variables is not None:
        variables = [v for v in variables if v in names]
    try:
        return scipy.io.loadmat(path if image is None else image, squeeze_me=True, struct_as_record=False,
                                variable_names=variables)
    except Exception as e:  # scipy raises many types on corrupt input; all mean the same here
        key = _broken_variable(path)
        where = f"variable {key!r}" if key else "file"
        raise FlightError(f"{path}: {where}: cannot read (truncated or corrupt file?): {_one_line(e)}") from None


# MAT v5 element and array-class codes (MATLAB "MAT-File Format", tables 1-1 and 1-3)
_MI_INT8, _MI_INT32, _MI_UINT32, _MI_MATRIX, _MI_COMPRESSED = 1, 5, 6, 14, 15


_MI_SIZE = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 9: 8, 12: 8, 13: 8}   # numeric element types


_MI_SIZES = size_table(_MI_SIZE)                                            # the same, for matruns


_MI_TEXT = {16, 17, 18}                                                     # miUTF8/16/32 (char only)


_MX_CELL, _MX_STRUCT, _MX_OBJECT, _MX_CHAR, _MX_SPARSE = 1, 2, 3, 4, 5      # 6..15: numeric classes


MAX_NESTING = 32            # cells / structs nested deeper than this: refused before scipy recurses into them
_FIRST_LOOK = (4096, 1 << 20)   # bytes of a compressed variable inflated to read its header (a long one: more)
_RUN_MIN = 8                # sibling elements left for matruns.numeric_run to be worth its numpy calls


class _Skip(Exception):
    """A top-level variable the reader does not use: not walked (nor decompressed) further."""


class _Header(Exception):
    """The header of a compressed top-level variable has been checked (its first look)."""


class _Inflater:
    """One compressed element's payload (a view of the mapped file) inflated in steps, the bytes
    appended to ``out`` (a BytesIO, the image scipy reads) or kept in ``buf``."""

    # compressed bytes in and inflated bytes out per call: what a corrupt stream loses of its
    # last call (zlib raises, the output of that call is gone) is what the walk cannot check
    STEP, OUT = 1 << 16, 1 << 20

    def __init__(self, payload, out=None, report=None):
        import zlib
        self.payload, self.out, self.report = payload, out, report
        self.d, self.used, self.got = zlib.decompressobj(), 0, 0
        self.buf = bytearray()

    def until(self, n: int) -> bool:
        """Inflate until n bytes are out. False when the stream ends first, or is corrupt: then
        what inflates before the error is kept (the failing call is repeated in small steps),
        for the walk to check as far as it goes."""
        import zlib
        d = self.d
        while self.got < n:
            if d.unconsumed_tail:
                piece = d.unconsumed_tail
            elif self.used < len(self.payload) and not d.eof:
                piece = self.payload[self.used:self.used + self.STEP]
                self.used = min(self.used + self.STEP, len(self.payload))
                if self.report is not None:
                    self.report(self.used)
            else:
                return False
            saved = d.copy()
            try:
                self._put(d.decompress(piece, self.OUT))
            except zlib.error:
                self._salvage(saved, piece)
                return False
        return True

    def _put(self, chunk: bytes) -> None:
        self.got += len(chunk)
        if self.out is None:
            self.buf += chunk
        else:
            self.out.write(chunk)

    def _salvage(self, d, piece) -> None:
        """The output of ``piece`` up to the point where the stream breaks (a wrong checksum
        comes after all of the data)."""
        import zlib
        for i in range(0, len(piece), 256):
            try:
                self._put(d.decompress(piece[i:i + 256]))
            except zlib.error:
                return


def _walk_file(path: Path, bo: str, wanted=None, keep: bool = False, progress=None):
    """Walk the array headers of a MAT v5 file (nested structs and cells included) before scipy
    reads it, and refuse what scipy cannot read safely:

    - headers claiming more elements than their bytes can hold: scipy makes
      ``np.empty(dims, object)`` for cell and struct arrays from the header alone (a 200-byte
      file claiming a 25000x20000 cell array costs 4 GB and 4 s before it fails). Each
      cell/struct element needs at least an 8-byte tag, each numeric element its bytes;
    - numeric data of a wrong element type, size or count, a complex flag without its
      imaginary part, unknown array classes: scipy 1.17 reads past the element and crashes the
      process (a segmentation fault, found by the byte-flip property test);
    - cells and structs nested deeper than MAX_NESTING: scipy's reader recurses once per level
      and crashes the process at ~30,000 (a 1.4 MB file);
    - a top-level variable that claims more than MAX_LOAD_BYTES, or more than the file holds.

    Only the top-level variables named in ``wanted`` are walked (None: all); the others are
    skipped without decompressing them (an unused 3 GiB compressed variable costs nothing: its
    first few KiB are inflated to read its name). Short or truncated files are left to scipy,
    which reports them.

    One pass: the file is read through a memory map (headers unpacked in place; the data the
    walk steps over is never read, nor copied), and a compressed variable is inflated once,
    here. Returns ``(names, image)``: the names of the top-level variables seen, and -- with
    ``keep``, when a wanted variable is compressed -- a BytesIO of the file as scipy should read
    it: the wanted variables only, the compressed ones inflated (it then holds the inflated
    data until scipy has read it). Else image is None: scipy reads the path (all uncompressed,
    or the walk could not follow the file and scipy reports why). progress: ``progress(done,
    total)`` in bytes of the file (``frontends.core.progress.tick``).
    """
    import io
    import mmap
    import struct as st

    II, I1, i1 = st.Struct(bo + "II"), st.Struct(bo + "I"), st.Struct(bo + "i")
    dims_fmt: dict = {}
    names: list = []        # top-level variable names, as the walk meets them
    top = {"claimed": 0, "held": 0, "named": False, "first_look": False}   # the current top-level element

    def bad(name, what):
        raise FlightError(f"{path}: {name}: {what}: corrupt file, refused before reading it")

    def head(buf, pos, end, name):
        """(position after the element and its padding, type, nbytes, its bytes, inline) of the
        element at pos, checked to end by ``end``; EOFError where the bytes end first."""
        if pos + 8 > len(buf):
            raise EOFError("element ends early")
        typ, nb = II.unpack_from(buf, pos)
        if typ >> 16:                              # small data element: its bytes in the tag
            nb = typ >> 16
            if nb > 4:
                bad(name, "small data element longer than 4 bytes")
            return pos + 8, typ & 0xFFFF, nb, buf[pos + 4:pos + 4 + nb], True
        pos += 8
        if pos + nb > end:
            bad(name, f"a data element of {nb} bytes runs past its array")
        nxt = pos + nb + (-nb % 8)
        if nxt > len(buf):
            raise EOFError("element ends early")
        return nxt, typ, nb, buf[pos:pos + nb], False

    def matrix(buf, pos, nbytes, name, depth=0):
        """Check the miMATRIX element of nbytes at pos (after its tag) in buf; returns the
        position after it."""
        if nbytes == 0:
            return pos                             # an empty cell / struct-field element
        if depth > MAX_NESTING:
            raise FlightError(f"{path}: {name}: cells or structs nested more than {MAX_NESTING} levels deep: "
                              "corrupt file, refused before reading it")
        end = pos + nbytes
        pos, typ, nb, flags, _ = head(buf, pos, end, name)
        if typ != _MI_UINT32 or nb != 8:
            bad(name, "array flags missing")
        word = I1.unpack_from(flags)[0]
        cls, is_complex = word & 0xFF, bool(word & 0x800)
        pos, typ, nb, dims_raw, _ = head(buf, pos, end, name)
        if typ != _MI_INT32 or nb < 8 or nb % 4:
            bad(name, "array dimensions missing")
        fmt = dims_fmt.get(nb) or dims_fmt.setdefault(nb, st.Struct(bo + f"{nb // 4}i"))
        dims = fmt.unpack_from(dims_raw)
        pos, typ, nb, vname, _ = head(buf, pos, end, name)
        if typ != _MI_INT8:
            bad(name, "array name missing")
        vname = bytes(vname).decode("latin-1", "replace")
        if depth == 0:
            if not top["named"]:
                names.append(vname)
                top["named"] = True
            if wanted is not None and vname not in wanted:
                raise _Skip
            if nbytes > MAX_LOAD_BYTES:
                raise FlightError(f"{path}: {vname}: claims {nbytes} bytes (more than "
                                  f"{MAX_LOAD_BYTES / 2**30:.0f} GiB): refused before reading it")
            if top["claimed"] > top["held"]:
                raise FlightError(f"{path}: variable {vname!r}: cannot read (truncated or corrupt file?): it "
                                  f"claims {top['claimed']} bytes, the file holds {top['held']} after its header")
            if top["first_look"]:
                raise _Header
        name = name or vname or "?"
        n = 1
        for d in dims:
            n *= d
        if any(d < 0 for d in dims) or (cls != _MX_SPARSE and n > end - pos):
            shape = "x".join(map(str, dims))
            raise FlightError(f"{path}: {name}: header claims a {shape} array ({n} elements) in {nbytes} "
                              "bytes: corrupt file, refused before allocating it")
        if cls == _MX_CHAR or 6 <= cls <= 15:
            for part in ("real", "imaginary")[: 1 + is_complex]:
                pos, typ, nb, _, _ = head(buf, pos, end, name)
                if typ in _MI_SIZE:
                    if nb != n * _MI_SIZE[typ]:
                        shape = "x".join(map(str, dims))
                        bad(name, f"{part} part of a {shape} array holds {nb} bytes of {_MI_SIZE[typ]}-byte values")
                elif not (cls == _MX_CHAR and typ in _MI_TEXT):
                    bad(name, f"{part} part of element type {typ}")
        elif cls in (_MX_CELL, _MX_STRUCT, _MX_OBJECT):
            nfields = 1
            if cls != _MX_CELL:
                if cls == _MX_OBJECT:
                    pos = head(buf, pos, end, name)[0]          # class name
                pos, typ, nb, fl, _ = head(buf, pos, end, name)
                pos, typ2, nb2, _, _ = head(buf, pos, end, name)
                if typ != _MI_INT32 or nb != 4 or typ2 != _MI_INT8:
                    bad(name, "struct field names missing")
                flen = i1.unpack_from(fl)[0]
                if flen <= 0 or nb2 % flen:
                    bad(name, f"struct field names of length {flen} in {nb2} bytes")
                nfields = nb2 // flen
            if n * nfields * 8 > end - pos:
                raise FlightError(f"{path}: {name}: header claims {n} x {nfields} cell/struct elements in "
                                  f"{end - pos} bytes: corrupt file, refused before allocating it")
            todo, wait, pause = n * nfields, 0, 0
            while todo:
                if not wait and todo >= _RUN_MIN and depth < MAX_NESTING:
                    # the common siblings (small numeric arrays) in one go; the walk goes on from
                    # the first it is not sure of; where few are common, it is asked less often
                    k, pos = numeric_run(buf, II, bo, pos, end, todo, _MI_SIZES)
                    todo -= k
                    if not todo:
                        break
                    pause = 0 if k >= _RUN_MIN else min(2 * pause + 1, 4096)
                    wait = pause
                elif wait:
                    wait -= 1
                _, typ, nb, _, inline = head(buf, pos, end, name)
                if typ != _MI_MATRIX or inline:
                    bad(name, f"cell or struct element of type {typ}")
                pos = matrix(buf, pos + 8, nb, name, depth + 1)
                todo -= 1
        elif cls != _MX_SPARSE:
            bad(name, f"array class {cls} is not supported")
        if pos < end:
            if end > len(buf):
                raise EOFError("element ends early")
            pos = end
        return pos

    def compressed(payload, off):
        """Walk one compressed top-level element (its payload at file offset off): its header
        from a first look, then -- when wanted -- all of it, inflated once (into the image with
        keep). False when the stream is not a matrix or ends early (scipy reports it); a stream
        that ends early or is corrupt is walked as far as it goes first, as scipy would read it."""
        nonlocal image
        report = None if progress is None else (lambda used: progress(off + used, size))
        z = _Inflater(payload, report=report)
        z.until(8)
        if z.got < 8:
            return False
        ityp, inb = II.unpack_from(z.buf)
        if ityp != _MI_MATRIX:
            return False
        top.update(claimed=0, held=0, named=False, first_look=True)   # inflated sizes: checked by the walk
        for look in _FIRST_LOOK:
            z.until(min(inb, look) + 8)
            try:
                matrix(z.buf, 8, inb, None)
            except _Header:
                break
            except EOFError:
                if look == _FIRST_LOOK[-1] or z.got >= inb + 8:
                    return False
        top["first_look"] = False
        if keep:
            if image is None:
                image = io.BytesIO()
                image.write(data[:128])
                for a, b in raw:
                    image.write(data[a:b])
            start = image.tell()
            image.write(z.buf)
            z.out, z.buf = image, bytearray()
            complete = z.until(inb + 8)
            view = image.getbuffer()
            try:
                matrix(view[start:], 8, inb, None)
            finally:
                view.release()
        else:
            complete = z.until(inb + 8)
            matrix(z.buf, 8, inb, None)
        # scipy reads the image only if the stream is whole: it ends where the element says,
        # and nothing of the element is left after it (else scipy reads the file, and says why)
        return complete and not z.until(inb + 9) and z.d.eof and not z.d.unused_data and z.used == len(payload)

    try:
        with open(path, "rb") as f:
            # unmapped when the last view of it goes (views may live on in a traceback)
            data = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
    except (OSError, ValueError):     # an empty file cannot be mapped: scipy reports it
        return names, None
    size = len(data)
    raw: list = []             # (start, stop) of the wanted uncompressed elements, for the image
    image = None               # the image (a BytesIO) once a wanted variable was compressed
    try:
        off = 128
        while off + 8 <= size:
            typ, nb = II.unpack_from(data, off)
            nxt = off + 8 + nb
            try:
                if typ == _MI_MATRIX:
                    top.update(claimed=nb, held=size - off - 8, named=False, first_look=False)
                    matrix(data[off + 8:min(nxt, size)], 0, nb, None)
                    if keep:
                        if image is None:
                            raw.append((off, nxt))
                        else:
                            image.write(data[off:nxt])
                elif typ == _MI_COMPRESSED:
                    if not compressed(data[off + 8:min(nxt, size)], off + 8):
                        return names, None
                elif keep:              # not a variable: scipy decides what it is
                    if image is None:
                        raw.append((off, nxt))
                    else:
                        image.write(data[off:nxt])
            except _Skip:
                pass
            if progress is not None:
                progress(min(nxt, size), size)
            off = nxt
    except FlightError:
        raise
    except Exception:        # short, truncated or odd files: scipy gives the reading error
        return names, None
    if image is not None:
        image.seek(0)
    return names, image


def _check_mat_sizes(path: Path, bo: str, wanted=None) -> list:
    """The checks of ``_walk_file``; returns the names of the top-level variables."""
    return _walk_file(path, bo, wanted)[0]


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
