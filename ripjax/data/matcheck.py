"""A structural check of MATLAB level-5 ``.mat`` files before ``scipy.io.loadmat`` reads them.

``scipy.io.loadmat`` (checked with scipy 1.17.1) can crash the interpreter (segmentation
fault) on a corrupted file, e.g. a data element whose type tag is unknown (one flipped
byte). :func:`check_mat5` walks the file's element tags in pure Python first (MATLAB's
"MAT-File Format", level 5: a 128-byte header, then tagged data elements; ``miMATRIX``
holds array flags, dimensions, a name and the data; ``miCOMPRESSED`` holds one
zlib-compressed element) and refuses, with a :class:`LogError`, a tag of an unknown type,
an element running past its parent, or an array whose data does not fill its dimensions.
Files that are not level 5 (level 4, v7.3) are left to scipy.
"""

from __future__ import annotations

import math
import struct
import zlib

from .log import LogError

__all__ = ["check_mat5"]

_ITEM = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 9: 8, 12: 8, 13: 8, 16: 1, 17: 2, 18: 4}  # bytes
_MATRIX, _COMPRESSED = 14, 15
_KNOWN = set(_ITEM) | {_MATRIX, _COMPRESSED}
_NUMERIC_CLASSES = set(range(4, 16)) - {5}  # char, double, single, (u)int8..64
_MAX_DEPTH = 32


class _Bad(Exception):
    pass


def _tag(buf, pos, end, e):
    if pos + 8 > end:
        raise _Bad(f"truncated element tag at byte {pos}")
    word, n = struct.unpack_from(e + "II", buf, pos)
    if word >> 16:  # small data element: type and size in the first word, data in the second
        typ, n = word & 0xFFFF, word >> 16
        if n > 4:
            raise _Bad(f"small data element of {n} bytes at byte {pos}")
        start, stop, nxt = pos + 4, pos + 4 + n, pos + 8
    else:
        typ = word
        start, stop = pos + 8, pos + 8 + n
        nxt = stop if typ == _COMPRESSED else stop + (-n % 8)
    if typ not in _KNOWN:
        raise _Bad(f"unknown data type {typ} at byte {pos}")
    if stop > end:
        raise _Bad(f"element at byte {pos} ({n} bytes) runs past its end (byte {end})")
    return typ, start, stop, min(nxt, end)


def _elements(buf, pos, end, e, depth):
    while pos < end:
        if end - pos < 8 and not any(buf[pos:end]):  # trailing padding
            return
        typ, start, stop, pos = _tag(buf, pos, end, e)
        if typ == _COMPRESSED:
            try:
                inner = zlib.decompressobj().decompress(bytes(buf[start:stop]), 1 << 31)
            except zlib.error as err:
                raise _Bad(f"corrupt compressed element at byte {start - 8}: {err}") from err
            _elements(inner, 0, len(inner), e, depth + 1)
        elif typ == _MATRIX:
            _matrix(buf, start, stop, e, depth + 1)


def _sub(buf, pos, end, e, want=None, what="sub-element"):
    typ, start, stop, nxt = _tag(buf, pos, end, e)
    if want is not None and typ not in want:
        raise _Bad(f"{what} at byte {pos} has type {typ}")
    return typ, start, stop, nxt


def _matrix(buf, pos, end, e, depth):
    if depth > _MAX_DEPTH:
        raise _Bad("arrays nested too deeply")
    if pos == end:  # an empty array
        return
    _, s, t, pos = _sub(buf, pos, end, e, {6}, "array flags")
    if t - s < 8:
        raise _Bad(f"array flags at byte {s} too short")
    flags = struct.unpack_from(e + "I", buf, s)[0]
    cls, is_complex = flags & 0xFF, bool(flags & 0x800)
    _, s, t, pos = _sub(buf, pos, end, e, {5}, "dimensions")
    if (t - s) % 4 or t - s < 8:
        raise _Bad(f"dimensions at byte {s}: {t - s} bytes")
    dims = struct.unpack_from(e + f"{(t - s) // 4}i", buf, s)
    if min(dims) < 0:
        raise _Bad(f"negative dimension at byte {s}")
    numel = math.prod(dims)
    if numel > 1 << 32:
        raise _Bad(f"dimensions {dims} too large")
    _, s, t, pos = _sub(buf, pos, end, e, {1, 2}, "array name")
    if cls in _NUMERIC_CLASSES:
        for _part in range(2 if is_complex else 1):
            typ, s, t, pos = _sub(buf, pos, end, e, set(_ITEM), "array data")
            if typ not in (16, 17, 18) and t - s != numel * _ITEM[typ]:
                raise _Bad(f"array data at byte {s}: {t - s} bytes for {numel} values of {_ITEM[typ]} bytes")
    elif cls == 1:  # cell
        for _ in range(numel):
            _, s, t, pos = _sub(buf, pos, end, e, {_MATRIX}, "cell element")
            _matrix(buf, s, t, e, depth + 1)
    elif cls in (2, 3):  # struct, object (object: class name first)
        if cls == 3:
            _, s, t, pos = _sub(buf, pos, end, e, {1, 2}, "class name")
        _, s, t, pos = _sub(buf, pos, end, e, {5}, "field name length")
        if t - s < 4:
            raise _Bad(f"field name length at byte {s} too short")
        width = struct.unpack_from(e + "i", buf, s)[0]
        _, s, t, pos = _sub(buf, pos, end, e, {1, 2}, "field names")
        if width <= 0 and t > s:
            raise _Bad(f"field name length {width}")
        nfields = (t - s) // width if width > 0 else 0
        for _ in range(numel * nfields):
            _, s, t, pos = _sub(buf, pos, end, e, {_MATRIX}, "field value")
            _matrix(buf, s, t, e, depth + 1)
    elif cls == 5:  # sparse: row indices, column indices, values (real, imaginary)
        for _part in range(4 if is_complex else 3):
            _, s, t, pos = _sub(buf, pos, end, e, set(_ITEM), "sparse data")
    else:
        raise _Bad(f"array class {cls} (function handle / opaque object) cannot be read")


def check_mat5(data: bytes, name: str) -> None:
    """Raise a one-line :class:`LogError` when ``data`` (a whole ``.mat`` file) is a level-5
    MAT file with a corrupt structure; return quietly otherwise (other levels included)."""
    if len(data) < 128 or data[126:128] not in (b"IM", b"MI"):
        return
    e = "<" if data[126:128] == b"IM" else ">"
    if struct.unpack_from(e + "H", data, 124)[0] != 0x0100:
        return  # v7.3 (0x0200, HDF5) and others: scipy says what it is
    try:
        _elements(memoryview(data), 128, len(data), e, 0)
    except _Bad as err:
        raise LogError(f"{name}: corrupt MATLAB file: {err}") from None
