"""The common shape of a MAT v5 struct or cell array -- a run of sibling elements that are each a
small numeric array (the fields of a course log's packets: ``t``, ``id``, ``p0..p4``, ``img``,
...) -- checked with numpy, in one go, instead of one Python call per element.

``numeric_run`` is the fast path of ``frontends.logs.matfile._walk_file``'s ``matrix()``: it
accepts a sibling only when the walk would accept it and step over it to the same place (a
subset of what the walk accepts: no complex, char, sparse, cell or struct elements, no slack or
odd alignment), and stops at the first sibling it is not sure of. The walk then checks that one
itself, with its messages. So the walk refuses exactly what it refused before, and says the
same; only the time spent on the common siblings changes.
"""
from __future__ import annotations

import numpy as np

_MI_MATRIX, _MI_INT8, _MI_INT32, _MI_UINT32 = 14, 1, 5, 6
_MIN_LEAF = 48          # bytes of the smallest numeric array: flags 16, dims 16, name tag 8, data tag 8
_MAX_DIMS = 8           # dimensions the fast path reads (more: the walk checks the element)


def size_table(mi_size: dict) -> np.ndarray:
    """Bytes per value of each numeric element type (0: not numeric), indexable by type."""
    t = np.zeros(max(mi_size) + 1, np.int64)
    for typ, n in mi_size.items():
        t[typ] = n
    return t


def numeric_run(buf, II, bo: str, pos: int, end: int, count: int, sizes: np.ndarray) -> tuple[int, int]:
    """(k, position after them): the first k of ``count`` sibling elements at ``pos`` (their
    tags; the parent ends at ``end``) that are each an empty element or a real numeric array
    whose header and data the walk would accept, laid out as the walk steps (element after
    element, 8-byte aligned, each data element ending its array). ``II``: a Struct of two
    uint32 in byte order ``bo`` ('<' or '>'); ``sizes``: ``size_table`` of the element types."""
    limit = min(end, len(buf))
    starts, nbs = [], []
    p = pos
    unpack = II.unpack_from
    for _ in range(count):                  # the siblings' tags, one after the other
        if p + 8 > limit or p & 7:
            break
        typ, nb = unpack(buf, p)
        if typ != _MI_MATRIX or nb & 7 or p + 8 + nb > limit:
            break
        starts.append(p)
        nbs.append(nb)
        p += 8 + nb
    if not starts:
        return 0, pos
    words = np.frombuffer(buf, dtype=np.dtype(bo + "u4"), count=len(buf) // 4)
    try:
        good = _numeric(words, np.array(starts, np.int64), np.array(nbs, np.int64), sizes)
    finally:
        del words           # a view of buf: a bytearray cannot grow, a memoryview be released, while it lives
    k = int(np.argmin(good)) if not good.all() else len(starts)
    return k, (starts[k] if k < len(starts) else p)


def _numeric(words: np.ndarray, P: np.ndarray, NB: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Per sibling (tag at byte P, NB bytes after it): True when it is empty, or a real numeric
    array the walk accepts (matfile ``matrix()``), its data element ending where it ends."""
    last = len(words) - 1

    def w(byte_pos):                        # the uint32 at each byte position (clipped: masked below)
        return words.take(np.clip(byte_pos >> 2, 0, last)).astype(np.int64)

    c = P + 8                               # the array's first element (flags)
    E = c + NB                              # where the array ends
    ok = NB >= _MIN_LEAF
    flags = w(c + 8)
    cls = flags & 0xFF
    nb_dims = w(c + 20)
    ok &= (w(c) == _MI_UINT32) & (w(c + 4) == 8) & (w(c + 16) == _MI_INT32)
    ok &= ((flags & 0x800) == 0) & (cls >= 6) & (cls <= 15)
    ok &= (nb_dims >= 8) & (nb_dims % 4 == 0) & (nb_dims <= 4 * _MAX_DIMS)
    n = np.ones_like(P)
    for j in range(_MAX_DIMS):              # the element count, as exact as the walk needs
        d = w(c + 24 + 4 * j)
        use = ok & (4 * j < nb_dims)
        ok &= ~use | (d < 2**31)            # int32 >= 0
        n = np.where(use, np.minimum(n, 2**32) * d, n)
    name = c + 24 + nb_dims + (-nb_dims % 8)
    t_name, nb_name = w(name), w(name + 4)
    small_name = ((t_name & 0xFFFF) == _MI_INT8) & ((t_name >> 16) >= 1) & ((t_name >> 16) <= 4)
    ok &= (t_name == _MI_INT8) | small_name
    q = np.where(small_name, name + 8, name + 8 + nb_name + (-nb_name % 8))     # the data element
    ok &= (q + 8 <= E) & (n <= E - q)
    t_data, nb_data = w(q), w(q + 4)
    small = (t_data >> 16) != 0
    typ = np.where(small, t_data & 0xFFFF, t_data)
    nb_data = np.where(small, t_data >> 16, nb_data)
    ok &= ~small | (nb_data <= 4)
    after = np.where(small, q + 8, q + 8 + nb_data + (-nb_data % 8))
    size = sizes.take(np.clip(typ, 0, len(sizes) - 1)) * (typ < len(sizes))
    ok &= (after <= E) & (size > 0) & (nb_data == n * size)
    return ok | (NB == 0)
