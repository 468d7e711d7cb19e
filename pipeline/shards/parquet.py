"""Read the flat Parquet files AV2 scenarios are stored in, with numba.

pyarrow spends about 1 ms on one scenario file, most of it building metadata objects,
per-column readers and Arrow arrays around a few hundred kilobytes of data. This reader
decodes the part of the format that AV2's files and the common writers (fastparquet,
pyarrow, pandas) produce: a one-level schema, snappy or no compression, data pages v1 and
v2, PLAIN and dictionary encodings of INT32, INT64, DOUBLE and string columns, without
nulls. On anything else (nested or encrypted files, other codecs or encodings, nulls,
annotated numbers, a structure that does not add up) ``read_flat`` returns ``None`` and
the caller reads the file with pyarrow, which is also what names the problem of a broken
file. Every offset is checked against the file, so a corrupt file cannot make it read
outside its buffers.

Format references: the Thrift compact protocol and ``parquet.thrift`` (field ids below).
"""

from __future__ import annotations

import os
from pathlib import Path

import numba as nb
import numpy as np

from pipeline.shards.words import copy, load64, store64

# Thrift compact protocol types.
_STOP, _TRUE, _FALSE, _BYTE, _I16, _I32, _I64, _DOUBLE, _BINARY, _LIST, _SET, _MAP, _STRUCT = \
    range(13)
# parquet.thrift enums.
_BOOLEAN, _INT32, _INT64, _INT96, _FLOAT, _DOUBLE_TYPE, _BYTE_ARRAY = range(7)
_REQUIRED, _OPTIONAL = 0, 1
_UNCOMPRESSED, _SNAPPY = 0, 1
_DATA_PAGE, _INDEX_PAGE, _DICTIONARY_PAGE, _DATA_PAGE_V2 = range(4)
_PLAIN, _PLAIN_DICTIONARY, _RLE, _RLE_DICTIONARY = 0, 2, 3, 8
_UTF8 = 0  # ConvertedType
_INT_32, _INT_64 = 17, 18  # ConvertedType of signed integers
_LOGICAL_STRING, _LOGICAL_INTEGER = 1, 10  # LogicalType union members

# Columns of the schema table: one row per SchemaElement (-1: field absent).
_S_TYPE, _S_REPETITION, _S_CHILDREN, _S_NAME, _S_NAME_END, _S_CONVERTED, _S_LOGICAL = range(7)
# Columns of the chunk table: one row per column chunk, row groups one after the other.
(_C_TYPE, _C_CODEC, _C_VALUES, _C_UNCOMPRESSED, _C_COMPRESSED, _C_DATA_PAGE, _C_DICTIONARY_PAGE,
 _C_EXTERNAL) = range(8)
_MAX_DEPTH = 32
_FIRST_PREFIX = 4096  # bytes of a page decompressed to find its first value
_MAX_ROWS = 1 << 26  # more rows than any scenario has: a corrupt footer, or pyarrow's job


class _Unsupported(ValueError):
    """Raised in Python for layouts outside this reader (numba raises plain ValueError)."""


@nb.njit(cache=True, inline="always")
def _copy_short(out, o, src, s, n):
    """``out[o:o + n] = src[s:s + n]`` for the short copies of snappy: 8-byte words where
    ``out`` has 8 bytes of slack (a source 8 or more bytes behind in ``out`` is fine: each
    word reads bytes already written), else bytes; long copies go to memmove."""
    if n > 64:
        copy(out, o, src, s, n)
    elif o + n + 8 <= out.size and s + n + 8 <= src.size:
        for k in range(0, n, 8):
            store64(out, o + k, load64(src, s + k))
    else:
        for k in range(n):
            out[o + k] = src[s + k]


# --------------------------------------------------------------------------------------------
# Thrift compact protocol
# --------------------------------------------------------------------------------------------

@nb.njit(cache=True, inline="always")
def _varint(buf, i, end):
    value = 0
    shift = 0
    while True:
        if i >= end or shift > 63:
            raise ValueError("truncated varint")
        b = np.int64(buf[i])
        i += 1
        value |= (b & 127) << shift
        if b < 128:
            return value, i
        shift += 7


@nb.njit(cache=True, inline="always")
def _zigzag(buf, i, end):
    value, i = _varint(buf, i, end)
    return (value >> 1) ^ -(value & 1), i


@nb.njit(cache=True, inline="always")
def _field(buf, i, end, last):
    """A struct field header: (field id, compact type, position); type 0 ends the struct."""
    if i >= end:
        raise ValueError("truncated struct")
    b = np.int64(buf[i])
    i += 1
    kind = b & 15
    if kind == _STOP:
        return 0, _STOP, i
    delta = b >> 4
    if delta:
        return last + delta, kind, i
    fid, i = _zigzag(buf, i, end)
    return fid, kind, i


@nb.njit(cache=True, inline="always")
def _list_header(buf, i, end):
    if i >= end:
        raise ValueError("truncated list")
    b = np.int64(buf[i])
    i += 1
    size = b >> 4
    if size == 15:
        size, i = _varint(buf, i, end)
    return size, b & 15, i


@nb.njit(cache=True, inline="always")
def _skip_scalar(buf, i, end, kind, in_list):
    if kind == _TRUE or kind == _FALSE:
        i += 1 if in_list else 0
    elif kind == _BYTE:
        i += 1
    elif kind == _I16 or kind == _I32 or kind == _I64:
        _, i = _varint(buf, i, end)
    elif kind == _DOUBLE:
        i += 8
    elif kind == _BINARY:
        n, i = _varint(buf, i, end)
        i += n
    else:
        raise ValueError("unknown thrift type")
    if i > end:
        raise ValueError("truncated value")
    return i


@nb.njit(cache=True)
def _skip(buf, i, end, kind, stack):
    """Skip the value of a struct field of compact type ``kind``; returns the position after.

    ``stack`` [D, 3] holds the open containers: (0 struct | 1 list | 2 map, values left,
    element types).
    """
    depth = 0
    in_list = False
    while True:
        if kind == _STRUCT or kind == _LIST or kind == _SET or kind == _MAP:
            if depth == stack.shape[0]:
                raise ValueError("thrift nesting too deep")
            if kind == _STRUCT:
                stack[depth, 0], stack[depth, 1], stack[depth, 2] = 0, 0, 0
            elif kind == _MAP:
                size, i = _varint(buf, i, end)
                types = 0
                if size:
                    if i >= end:
                        raise ValueError("truncated map")
                    types = np.int64(buf[i])
                    i += 1
                stack[depth, 0], stack[depth, 1], stack[depth, 2] = 2, 2 * size, types
            else:
                size, element, i = _list_header(buf, i, end)
                stack[depth, 0], stack[depth, 1], stack[depth, 2] = 1, size, element
            depth += 1
        else:
            i = _skip_scalar(buf, i, end, kind, in_list)
        while True:  # the next value to skip, closing finished containers
            if depth == 0:
                return i
            top = depth - 1
            if stack[top, 0] == 0:
                _, kind, i = _field(buf, i, end, 0)
                if kind == _STOP:
                    depth -= 1
                    continue
                in_list = False
                break
            if stack[top, 1] == 0:
                depth -= 1
                continue
            stack[top, 1] -= 1
            if stack[top, 0] == 1:
                kind = stack[top, 2]
            else:  # map entries alternate key (high nibble) and value (low nibble) types
                kind = stack[top, 2] >> 4 if stack[top, 1] % 2 else stack[top, 2] & 15
            in_list = True
            break


# --------------------------------------------------------------------------------------------
# File metadata
# --------------------------------------------------------------------------------------------

@nb.njit(cache=True)
def _schema_element(buf, i, end, row, stack):
    row[:] = -1
    fid = 0
    while True:
        fid, kind, i = _field(buf, i, end, fid)
        if kind == _STOP:
            return i
        if kind == _I32 and fid in (1, 3, 5, 6):
            value, i = _zigzag(buf, i, end)
            row[(0, _S_TYPE, 0, _S_REPETITION, 0, _S_CHILDREN, _S_CONVERTED)[fid]] = value
        elif kind == _BINARY and fid == 4:
            n, i = _varint(buf, i, end)
            row[_S_NAME], row[_S_NAME_END] = i, i + n
            i += n
            if i > end:
                raise ValueError("truncated name")
        elif kind == _STRUCT and fid == 10:  # LogicalType: a union, its one field says which
            member, member_kind, i = _field(buf, i, end, 0)
            row[_S_LOGICAL] = member
            if member_kind != _STOP:
                i = _skip(buf, i, end, member_kind, stack)
                _, closing, i = _field(buf, i, end, member)
                if closing != _STOP:
                    raise ValueError("logical type with two members")
        else:
            i = _skip(buf, i, end, kind, stack)


@nb.njit(cache=True)
def _column_meta(buf, i, end, row, stack):
    fid = 0
    while True:
        fid, kind, i = _field(buf, i, end, fid)
        if kind == _STOP:
            return i
        if kind == _I32 and (fid == 1 or fid == 4):
            value, i = _zigzag(buf, i, end)
            row[_C_TYPE if fid == 1 else _C_CODEC] = value
        elif kind == _I64 and fid in (5, 6, 7, 9, 11):
            value, i = _zigzag(buf, i, end)
            row[(0, 0, 0, 0, 0, _C_VALUES, _C_UNCOMPRESSED, _C_COMPRESSED, 0, _C_DATA_PAGE, 0,
                 _C_DICTIONARY_PAGE)[fid]] = value
        else:
            i = _skip(buf, i, end, kind, stack)


@nb.njit(cache=True)
def _column_chunk(buf, i, end, row, stack):
    row[:] = -1
    row[_C_EXTERNAL] = 0
    fid = 0
    while True:
        fid, kind, i = _field(buf, i, end, fid)
        if kind == _STOP:
            return i
        if kind == _STRUCT and fid == 3:
            i = _column_meta(buf, i, end, row, stack)
        else:
            if fid == 1 or fid == 8 or fid == 9:  # data in another file, or encrypted
                row[_C_EXTERNAL] = 1
            i = _skip(buf, i, end, kind, stack)


@nb.njit(cache=True)
def _struct_list(buf, i, end):
    """The header of a list of structs: (size, position); each struct takes a byte at least."""
    size, element, i = _list_header(buf, i, end)
    if element != _STRUCT or size > end - i:
        raise ValueError("bad list of structs")
    return size, i


@nb.njit(cache=True)
def _footer(buf, i, end):
    """Parse FileMetaData in ``buf[i:end]``.

    Returns (schema [S, 7] int64, chunks [G * C, 8] int64, rows per group [G] int64, C).
    """
    stack = np.empty((_MAX_DEPTH, 3), dtype=np.int64)
    schema = np.empty((0, 7), dtype=np.int64)
    chunks = np.empty((0, 8), dtype=np.int64)
    group_rows = np.empty(0, dtype=np.int64)
    num_columns = -1
    fid = 0
    while True:
        fid, kind, i = _field(buf, i, end, fid)
        if kind == _STOP:
            break
        if kind == _LIST and fid == 2:
            size, i = _struct_list(buf, i, end)
            schema = np.empty((size, 7), dtype=np.int64)
            for k in range(size):
                i = _schema_element(buf, i, end, schema[k], stack)
        elif kind == _LIST and fid == 4:
            size, i = _struct_list(buf, i, end)
            group_rows = np.full(size, -1, dtype=np.int64)
            for g in range(size):
                group_fid = 0
                while True:
                    group_fid, group_kind, i = _field(buf, i, end, group_fid)
                    if group_kind == _STOP:
                        break
                    if group_kind == _LIST and group_fid == 1:
                        count, i = _struct_list(buf, i, end)
                        if num_columns < 0:
                            num_columns = count
                            chunks = np.empty((size * count, 8), dtype=np.int64)
                        elif count != num_columns:
                            raise ValueError("row groups with different columns")
                        for c in range(count):
                            i = _column_chunk(buf, i, end, chunks[g * count + c], stack)
                    elif group_kind == _I64 and group_fid == 3:
                        group_rows[g], i = _zigzag(buf, i, end)
                    else:
                        i = _skip(buf, i, end, group_kind, stack)
        elif fid == 8:
            raise ValueError("encrypted file")
        else:
            i = _skip(buf, i, end, kind, stack)
    _check_flat(schema, chunks, group_rows, num_columns)
    return schema, chunks, group_rows, num_columns


@nb.njit(cache=True)
def _check_flat(schema, chunks, group_rows, num_columns):
    """A one-level schema whose chunks, row group by row group, are its leaves in order."""
    leaves = schema.shape[0] - 1
    if leaves < 1 or schema[0, _S_CHILDREN] != leaves or num_columns != leaves:
        raise ValueError("not a flat schema")
    for k in range(1, leaves + 1):
        if schema[k, _S_CHILDREN] > 0 or schema[k, _S_TYPE] < 0 or \
                schema[k, _S_REPETITION] != _REQUIRED and schema[k, _S_REPETITION] != _OPTIONAL:
            raise ValueError("nested or repeated column")
    for g in range(group_rows.size):
        if group_rows[g] < 0:
            raise ValueError("row group without a row count")
        for c in range(num_columns):
            chunk = chunks[g * num_columns + c]
            if chunk[_C_EXTERNAL] or chunk[_C_TYPE] != schema[c + 1, _S_TYPE] or \
                    chunk[_C_VALUES] != group_rows[g]:
                raise ValueError("column chunk does not match the schema")


# --------------------------------------------------------------------------------------------
# Pages
# --------------------------------------------------------------------------------------------

@nb.njit(cache=True)
def _page_header(buf, i, end, stack):
    """Returns (page header [10] int64, position of the page data).

    Header: type, uncompressed size, compressed size, values, encoding, level encoding
    (v1), v2: nulls, definition level bytes, repetition level bytes, compressed flag.
    """
    header = np.full(10, -1, dtype=np.int64)
    header[9] = 1  # is_compressed defaults to true
    fid = 0
    while True:
        fid, kind, i = _field(buf, i, end, fid)
        if kind == _STOP:
            return header, i
        if kind == _I32 and fid <= 3:
            header[fid - 1], i = _zigzag(buf, i, end)
        elif kind == _STRUCT and fid in (5, 7, 8):
            inner = 0
            while True:
                inner, inner_kind, i = _field(buf, i, end, inner)
                if inner_kind == _STOP:
                    break
                if fid == 8 and (inner_kind == _TRUE or inner_kind == _FALSE) and inner == 7:
                    header[9] = 1 if inner_kind == _TRUE else 0
                elif inner_kind == _I32 and fid == 5 and inner <= 3:
                    header[3 + inner - 1], i = _zigzag(buf, i, end)  # values, encoding, levels
                elif inner_kind == _I32 and fid == 7 and inner <= 2:
                    header[3 + inner - 1], i = _zigzag(buf, i, end)
                elif inner_kind == _I32 and fid == 8 and inner <= 6 and inner != 3:
                    header[(0, 3, 6, 0, 4, 7, 8)[inner]], i = _zigzag(buf, i, end)
                else:
                    i = _skip(buf, i, end, inner_kind, stack)
        else:
            i = _skip(buf, i, end, kind, stack)


@nb.njit(cache=True)
def _repeat(out, o, offset, n):
    """A long overlapping copy: the pattern of ``offset`` bytes, one period at a time."""
    while n > 0:
        step = min(n, offset)
        copy(out, o, out, o - offset, step)
        o += step
        n -= step


@nb.njit(cache=True)
def _snappy(src, i, end, out, stop):
    """Decompress the raw snappy block ``src[i:end]`` into ``out``, stopping once ``stop``
    bytes are out (the whole block when ``stop`` is its length). Returns the bytes written."""
    size, i = _varint(src, i, end)
    if size != out.size:
        raise ValueError("snappy size differs from the page header")
    o = 0
    while o < stop:
        if i >= end:
            raise ValueError("truncated snappy block")
        tag = np.int64(src[i])
        i += 1
        if tag & 3 == 0:  # literal
            n = tag >> 2
            if n >= 60:
                width = n - 59
                if i + width > end:
                    raise ValueError("truncated snappy literal")
                n = 0
                for b in range(width):
                    n |= np.int64(src[i + b]) << (8 * b)
                i += width
            n += 1
            if i + n > end or o + n > size:
                raise ValueError("snappy literal out of bounds")
            _copy_short(out, o, src, i, n)
            i += n
            o += n
            continue
        if tag & 3 == 1:
            if i >= end:
                raise ValueError("truncated snappy copy")
            n = ((tag >> 2) & 7) + 4
            offset = ((tag >> 5) << 8) | np.int64(src[i])
            i += 1
        else:
            width = 2 if tag & 3 == 2 else 4
            if i + width > end:
                raise ValueError("truncated snappy copy")
            n = (tag >> 2) + 1
            offset = 0
            for b in range(width):
                offset |= np.int64(src[i + b]) << (8 * b)
            i += width
        if offset == 0 or offset > o or o + n > size:
            raise ValueError("snappy copy out of bounds")
        if offset >= 8 and (offset >= n or n <= 64):
            _copy_short(out, o, out, o - offset, n)
        elif offset >= 8:
            _repeat(out, o, offset, n)
        else:  # a pattern shorter than a word, repeated
            for k in range(n):
                out[o + k] = out[o - offset + k]
        o += n
    return o


@nb.njit(cache=True)
def _page_data(buf, i, header, codec, prefix):
    """The uncompressed data of the page at ``buf[i:i + compressed size]`` and its usable
    length (at least ``prefix`` bytes, or all). V2 levels are not compressed: kept in front."""
    compressed, size = header[2], header[1]
    if compressed < 0 or size < 0 or i + compressed > buf.size:
        raise ValueError("page out of bounds")
    levels = 0
    if header[0] == _DATA_PAGE_V2:
        levels = header[7] + header[8]
        if header[7] < 0 or header[8] < 0 or levels > compressed or levels > size:
            raise ValueError("bad v2 level lengths")
    if codec == _UNCOMPRESSED or (header[0] == _DATA_PAGE_V2 and header[9] == 0):
        if compressed != size:
            raise ValueError("uncompressed page with two sizes")
        return buf[i:i + size], size
    if codec != _SNAPPY:
        raise ValueError("unsupported codec")
    out = np.empty(size, dtype=np.uint8)
    copy(out, 0, buf, i, levels)
    stop = min(prefix, size - levels)
    done = _snappy(buf, i + levels, i + compressed, out[levels:], stop)
    return out, levels + done


@nb.njit(cache=True)
def _hybrid(page, p, end, width, lut, out, row, count):
    """Decode ``count`` values of the RLE/bit-packed hybrid encoding at ``page[p:end]``,
    writing ``lut[value]`` to ``out[row:]``. Returns the position after the last run read."""
    if width > 32:
        raise ValueError("bit width over 32")
    mask = (np.int64(1) << width) - 1
    umask = np.uint64(mask)
    k = 0
    while k < count:
        header, p = _varint(page, p, end)
        if header & 1:  # bit-packed groups of 8 values
            n = (header >> 1) * 8
            take = min(n, count - k)
            q = p
            if q + (take * width + 7) // 8 > end:
                raise ValueError("truncated bit-packed run")
            p += (header >> 1) * width  # past ``end`` only if the page is cut after the last
            fast = take if q + (take * width + 7) // 8 + 8 <= end else 0  # 8-byte loads fit
            for j in range(fast):
                bit = j * width
                value = np.int64((load64(page, q + (bit >> 3)) >> np.uint64(bit & 7)) & umask)
                if value >= lut.size:
                    raise ValueError("dictionary index out of range")
                out[row + k + j] = lut[value]
            for j in range(fast, take):
                bit = j * width
                value = np.int64(0)
                for b in range(((bit & 7) + width + 7) // 8):
                    value |= np.int64(page[q + (bit >> 3) + b]) << (8 * b)
                value = (value >> (bit & 7)) & mask
                if value >= lut.size:
                    raise ValueError("dictionary index out of range")
                out[row + k + j] = lut[value]
            k += take
        else:  # one value repeated
            n = header >> 1
            value = np.int64(0)
            nbytes = (width + 7) // 8
            if p + nbytes > end:
                raise ValueError("truncated run")
            for b in range(nbytes):
                value |= np.int64(page[p + b]) << (8 * b)
            p += nbytes
            if value >= lut.size:
                raise ValueError("dictionary index out of range")
            take = min(n, count - k)
            out[row + k:row + k + take] = lut[value]
            k += take
    return p


_LEVEL_LUT = np.array([0, 1], dtype=np.int64)


@nb.njit(cache=True)
def _values_start(page, length, header, optional):
    """Where the values of a data page start, after checking it has no nulls."""
    values = header[3]
    if header[0] == _DATA_PAGE_V2:
        if header[6] != 0 or header[8] != 0:
            raise ValueError("nulls or repetition levels")
        return header[7]
    if not optional:
        return 0
    if header[5] != _RLE or length < 4:
        raise ValueError("unsupported definition levels")
    size = 0
    for b in range(4):
        size |= np.int64(page[b]) << (8 * b)
    if 4 + size > length:
        raise ValueError("truncated definition levels")
    levels = np.empty(values, dtype=np.int64)
    _hybrid(page, 4, 4 + size, 1, _LEVEL_LUT, levels, 0, values)
    if levels.sum() != values:
        raise ValueError("nulls")
    return 4 + size


@nb.njit(cache=True)
def _plain_fixed(page, p, end, ptype, out, row, count):
    """``count`` PLAIN INT32/INT64/DOUBLE values into int64 ``out`` (bit patterns kept)."""
    width = 4 if ptype == _INT32 else 8
    if p + count * width > end:
        raise ValueError("truncated values")
    if width == 8:
        copy(out.view(np.uint8), 8 * row, page, p, 8 * count)
    else:
        for k in range(count):
            q = p + 4 * k
            value = (np.int64(page[q]) | np.int64(page[q + 1]) << 8
                     | np.int64(page[q + 2]) << 16 | np.int64(page[q + 3]) << 24)
            out[row + k] = value - (np.int64(1) << 32) if value >= 1 << 31 else value
    return p + count * width


@nb.njit(cache=True)
def _dictionary_indices(page, p, end, lut, out, row, count):
    if p >= end:
        raise ValueError("missing index bit width")
    return _hybrid(page, p + 1, end, np.int64(page[p]), lut, out, row, count)


# --------------------------------------------------------------------------------------------
# String columns: values interned by hashing, codes in order of first appearance
# --------------------------------------------------------------------------------------------

@nb.njit(cache=True)
def _equal(a, s, n, b, t):
    """``a[s:s + n] == b[t:t + n]`` (8 bytes at a time)."""
    if n < 8:
        for k in range(n):
            if a[s + k] != b[t + k]:
                return False
        return True
    for k in range(0, n - 8, 8):
        if load64(a, s + k) != load64(b, t + k):
            return False
    return load64(a, s + n - 8) == load64(b, t + n - 8)


@nb.njit(cache=True, inline="always")
def _hash(a, s, n):
    """A 64-bit hash of ``a[s:s + n]``, a word at a time."""
    h = np.uint64(n) * np.uint64(0x9E3779B97F4A7C15)
    k = 0
    while k + 8 <= n:
        h = (h ^ load64(a, s + k)) * np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(31)
        k += 8
    tail = np.uint64(0)
    for b in range(n - k):
        tail |= np.uint64(a[s + k + b]) << np.uint64(8 * b)
    h = (h ^ tail) * np.uint64(0x94D049BB133111EB)
    return h ^ (h >> np.uint64(29))


@nb.njit(cache=True)
def _rehash(hashes, count, size):
    """An open-addressing table of ``size`` slots holding codes ``0..count-1``."""
    table = np.full(size, -1, dtype=np.int64)
    mask = np.uint64(size - 1)
    for code in range(count):
        slot = np.int64(hashes[code] & mask)
        while table[slot] >= 0:
            slot = (slot + 1) & (size - 1)
        table[slot] = code
    return table


@nb.njit(cache=True)
def _intern(page, s, n, strings, offsets, hashes, count, table):
    """The code of ``page[s:s + n]`` among the ``count`` strings so far, adding it if new.
    Returns (code, count, table): the table is rebuilt twice as large when half full."""
    h = _hash(page, s, n)
    mask = table.size - 1
    slot = np.int64(h & np.uint64(mask))
    while table[slot] >= 0:
        code = table[slot]
        start = offsets[code]
        if hashes[code] == h and offsets[code + 1] - start == n and \
                _equal(page, s, n, strings, start):
            return code, count, table
        slot = (slot + 1) & mask
    if offsets[count] + n > strings.size or count + 1 >= offsets.size:
        raise ValueError("strings past the chunk sizes")
    copy(strings, offsets[count], page, s, n)
    offsets[count + 1] = offsets[count] + n
    hashes[count] = h
    table[slot] = count
    count += 1
    if 2 * count > table.size:
        table = _rehash(hashes, count, 2 * table.size)
    return count - 1, count, table


@nb.njit(cache=True)
def _plain_strings(page, p, end, codes, row, count, strings, offsets, hashes, num, table):
    """``count`` PLAIN BYTE_ARRAY values, interned into ``codes[row:]``."""
    last_s, last_n, last_code = -1, -1, -1
    for k in range(count):
        if p + 4 > end:
            raise ValueError("truncated string length")
        n = (np.int64(page[p]) | np.int64(page[p + 1]) << 8 | np.int64(page[p + 2]) << 16
             | np.int64(page[p + 3]) << 24)
        p += 4
        if p + n > end:
            raise ValueError("truncated string")
        if n == last_n and _equal(page, p, n, page, last_s):  # rows come grouped by track
            code = last_code
        else:
            code, num, table = _intern(page, p, n, strings, offsets, hashes, num, table)
        codes[row + k] = code
        last_s, last_n, last_code = p, n, code
        p += n
    return p, num, table


# --------------------------------------------------------------------------------------------
# Columns
# --------------------------------------------------------------------------------------------

@nb.njit(cache=True)
def _column(buf, chunks, optional, ptype, num_rows, limit):
    """Decode the first ``limit`` rows of a column whose chunks are ``chunks`` [G, 8].

    Returns (values [num_rows] int64, offsets [U + 1], bytes): INT32/INT64/DOUBLE values as
    int64 bit patterns; a string column as codes numbering its ``U`` distinct values by
    first appearance, value ``u`` being ``bytes[offsets[u]:offsets[u + 1]]``.
    """
    string = ptype == _BYTE_ARRAY
    stack = np.empty((_MAX_DEPTH, 3), dtype=np.int64)
    capacity = 0
    for c in range(chunks.shape[0]):
        capacity += max(chunks[c, _C_UNCOMPRESSED], 0) if string else 0
    strings = np.empty(capacity, dtype=np.uint8)
    offsets = np.empty(num_rows + 2 if string else 1, dtype=np.int64)
    offsets[0] = 0
    hashes = np.empty(offsets.size, dtype=np.uint64)
    table = np.full(64, -1, dtype=np.int64)
    num = 0
    values = np.empty(num_rows, dtype=np.int64)
    row = 0
    for c in range(chunks.shape[0]):
        chunk = chunks[c]
        i = chunk[_C_DATA_PAGE] if chunk[_C_DICTIONARY_PAGE] < 0 else \
            min(chunk[_C_DATA_PAGE], chunk[_C_DICTIONARY_PAGE])
        end = i + chunk[_C_COMPRESSED]
        if i < 4 or end > buf.size:
            raise ValueError("column chunk out of bounds")
        dictionary = np.empty(0, dtype=np.int64)
        chunk_end_row = row + chunk[_C_VALUES]
        while row < chunk_end_row:
            header, i = _page_header(buf, i, end, stack)
            prefix = _FIRST_PREFIX if limit < num_rows and header[0] != _DICTIONARY_PAGE \
                else buf.size
            page, length = _page_data(buf, i, header, chunk[_C_CODEC], prefix)
            i += header[2]
            if header[0] == _DICTIONARY_PAGE:
                size = header[3]
                if header[4] != _PLAIN and header[4] != _PLAIN_DICTIONARY or size < 0:
                    raise ValueError("unsupported dictionary encoding")
                dictionary = np.empty(size, dtype=np.int64)
                if not string:
                    _plain_fixed(page, 0, length, ptype, dictionary, 0, size)
                    continue
                if num + size + 2 > offsets.size:
                    offsets = np.concatenate((offsets, np.empty(size, dtype=np.int64)))
                    hashes = np.concatenate((hashes, np.empty(size, dtype=np.uint64)))
                slots = table.size
                while slots < 2 * (num + size):
                    slots *= 2
                if slots > table.size:
                    table = _rehash(hashes, num, slots)
                _, num, table = _plain_strings(page, 0, length, dictionary, 0, size, strings,
                                               offsets, hashes, num, table)
            elif header[0] == _DATA_PAGE or header[0] == _DATA_PAGE_V2:
                count = header[3]
                if count < 0 or row + count > chunk_end_row:
                    raise ValueError("page values past the chunk")
                p = _values_start(page, length, header, optional)
                take = min(count, limit - row)
                if header[4] == _PLAIN and string:
                    _, num, table = _plain_strings(page, p, length, values, row, take, strings,
                                                   offsets, hashes, num, table)
                elif header[4] == _PLAIN:
                    _plain_fixed(page, p, length, ptype, values, row, take)
                elif header[4] == _RLE_DICTIONARY or header[4] == _PLAIN_DICTIONARY:
                    _dictionary_indices(page, p, length, dictionary, values, row, take)
                else:
                    raise ValueError("unsupported encoding")
                row += count
                if row >= limit:
                    return values, offsets[:num + 1], strings
            elif header[0] != _INDEX_PAGE:
                raise ValueError("unknown page type")
    if row != num_rows:
        raise ValueError("rows differ from the row groups")
    return values, offsets[:num + 1], strings


# --------------------------------------------------------------------------------------------
# Python side
# --------------------------------------------------------------------------------------------

def _decode_strings(offsets: np.ndarray, strings: np.ndarray) -> list[str]:
    data = strings[:offsets[-1]].tobytes()
    if not data.isascii():
        return [data[a:b].decode() for a, b in zip(offsets[:-1], offsets[1:], strict=True)]
    text = data.decode("ascii")  # one decode, then character offsets are byte offsets
    return [text[a:b] for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist(), strict=True)]


def _readable(row: np.ndarray, kind: str) -> bool:
    """Whether a leaf is what ``kind`` reads without annotations changing its values."""
    ptype, converted, logical = row[_S_TYPE], row[_S_CONVERTED], row[_S_LOGICAL]
    if kind == "string":
        return ptype == _BYTE_ARRAY and (converted == _UTF8 or logical == _LOGICAL_STRING)
    if ptype == _DOUBLE_TYPE:
        return converted < 0 and logical < 0
    return ptype in (_INT32, _INT64) and converted in (-1, _INT_32, _INT_64) and \
        logical in (-1, _LOGICAL_INTEGER)


def read_flat(source: Path | np.ndarray, columns: dict[str, str]) -> dict[str, object] | None:
    """Read ``columns`` of a flat Parquet file (a path, or its bytes from ``read_file``), or
    ``None`` where this reader does not apply.

    ``columns`` maps a name to what to read: ``"float"`` (float64 [R]), ``"int"`` (int64 [R]),
    ``"string"`` ((codes [R] int64, distinct values list[str]), codes by first appearance),
    or ``"first"`` (row 0 of a string or integer column: a Python str or int).
    """
    if isinstance(source, np.ndarray):
        buf = source
    else:
        try:
            buf = read_file(source)
        except OSError:
            return None
    try:
        return _read(buf, columns)
    except (ValueError, MemoryError):  # MemoryError: sizes from a corrupt header
        return None


def read_file(path: Path) -> np.ndarray:
    """The bytes of ``path`` in a writable array (a third faster than ``np.fromfile``)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        buf = np.empty(os.fstat(fd).st_size, dtype=np.uint8)
        done = 0
        while done < buf.size:
            n = os.readv(fd, [buf[done:]])
            if n == 0:
                raise OSError(f"{path} shrank while being read")
            done += n
    finally:
        os.close(fd)
    return buf


def _read(buf: np.ndarray, columns: dict[str, str]) -> dict[str, object]:
    n = buf.size
    if n < 12 or buf[:4].tobytes() != b"PAR1" or buf[-4:].tobytes() != b"PAR1":
        raise _Unsupported("not a plain Parquet file")
    footer = int(buf[-8:-4].view("<u4")[0])
    if footer + 12 > n:
        raise _Unsupported("footer out of bounds")
    start = n - 8 - footer
    schema, chunks, group_rows, num_columns = _footer(buf, start, n - 8)
    text = buf[start:n - 8].tobytes()
    leaves = {text[row[_S_NAME] - start:row[_S_NAME_END] - start].decode(): (c, row)
              for c, row in enumerate(schema[1:].tolist())}
    num_rows = int(group_rows.sum())
    if num_rows > _MAX_ROWS:
        raise _Unsupported(f"{num_rows} rows")
    out = {}
    for name, kind in columns.items():
        if name not in leaves:
            raise _Unsupported(f"no column {name}")
        c, row = leaves[name]
        column = np.ascontiguousarray(chunks[c::num_columns])  # one compiled layout
        optional = row[_S_REPETITION] == _OPTIONAL
        string = row[_S_TYPE] == _BYTE_ARRAY
        if kind == "first":
            if num_rows == 0 or not _readable(row, "string" if string else "number") or \
                    row[_S_TYPE] == _DOUBLE_TYPE:
                raise _Unsupported(f"column {name}")
            if string:
                codes, offsets, strings = _column(buf, column, optional, row[_S_TYPE], num_rows, 1)
                code = codes[0]
                out[name] = strings[offsets[code]:offsets[code + 1]].tobytes().decode()
            else:
                out[name] = int(_column(buf, column, optional, row[_S_TYPE], num_rows, 1)[0][0])
        elif kind == "string":
            if not _readable(row, "string"):
                raise _Unsupported(f"column {name}")
            codes, offsets, strings = _column(buf, column, optional, row[_S_TYPE], num_rows,
                                              num_rows)
            out[name] = (codes, _decode_strings(offsets, strings))
        else:
            if not _readable(row, "number") or (kind == "float") != (row[_S_TYPE] == _DOUBLE_TYPE):
                raise _Unsupported(f"column {name}")
            bits, _, _ = _column(buf, column, optional, row[_S_TYPE], num_rows, num_rows)
            out[name] = bits.view(np.float64) if kind == "float" else bits
    return out
