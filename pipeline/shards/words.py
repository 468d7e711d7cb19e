"""Unaligned 64-bit loads and stores, memmove, bit counts, wide multiplication and float bit
casts, for numba kernels.

numba's array code has no unaligned word access, and its slice copies go a byte at a time.
Each function leaves bounds to its caller.
"""

from __future__ import annotations

import numba as nb
from llvmlite import ir
from numba.core import cgutils
from numba.extending import intrinsic


@intrinsic
def copy(typingctx, dst, dst_start, src, src_start, count):
    """``dst[dst_start:dst_start + count] = src[src_start:...]`` by memmove (bounds: caller)."""
    sig = nb.types.void(dst, nb.int64, src, nb.int64, nb.int64)

    def codegen(context, builder, signature, args):
        dst_array = context.make_array(signature.args[0])(context, builder, args[0])
        src_array = context.make_array(signature.args[2])(context, builder, args[2])
        cgutils.raw_memmove(builder, builder.gep(dst_array.data, [args[1]]),
                            builder.gep(src_array.data, [args[3]]), args[4], 1)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def load64(typingctx, array, start):
    """The little-endian uint64 at byte ``start`` of a uint8 array, unaligned (bounds: caller)."""
    sig = nb.uint64(array, nb.int64)

    def codegen(context, builder, signature, args):
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        pointer = builder.bitcast(builder.gep(data, [args[1]]), ir.IntType(64).as_pointer())
        return builder.load(pointer, align=1)

    return sig, codegen


@intrinsic
def store64(typingctx, array, start, value):
    """Store a uint64 at byte ``start`` of a uint8 array, unaligned (bounds: caller)."""
    sig = nb.types.void(array, nb.int64, nb.uint64)

    def codegen(context, builder, signature, args):
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        pointer = builder.bitcast(builder.gep(data, [args[1]]), ir.IntType(64).as_pointer())
        builder.store(args[2], pointer, align=1)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def mul_high(typingctx, a, b):
    """The high 64 bits of the 128-bit product of two uint64."""
    sig = nb.uint64(nb.uint64, nb.uint64)

    def codegen(context, builder, signature, args):
        wide = ir.IntType(128)
        product = builder.mul(builder.zext(args[0], wide), builder.zext(args[1], wide))
        return builder.trunc(builder.lshr(product, ir.Constant(wide, 64)), ir.IntType(64))

    return sig, codegen


@intrinsic
def bit_length(typingctx, value):
    """Number of significant bits of a non-negative int64 (0 for 0)."""
    sig = nb.int64(nb.int64)

    def codegen(context, builder, signature, args):
        zeros = builder.ctlz(args[0], ir.Constant(ir.IntType(1), 0))
        return builder.sub(ir.Constant(ir.IntType(64), 64), zeros)

    return sig, codegen


@intrinsic
def count_trailing_zeros(typingctx, value):
    """The number of trailing zero bits of a uint64 (64 for zero)."""
    sig = nb.uint64(nb.uint64)

    def codegen(context, builder, signature, args):
        return builder.cttz(args[0], ir.Constant(ir.IntType(1), 0))

    return sig, codegen


@intrinsic
def bits_float(typingctx, value):
    """The float64 with the bit pattern of a uint64."""
    sig = nb.float64(nb.uint64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen
