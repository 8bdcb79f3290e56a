"""The kernels' fixed-order sums as explicit 4-lane vectors (LLVM ``<4 x double>``), not left to the vectoriser.

The order is the one ``dnpg.kernels.critic`` defines: a sum over a row of d terms is four partial sums, lane l
taking the terms of index l mod 4 in index order, the last d mod 4 terms added into lane 0 in index order, and the
four added as (s0 + s1) + (s2 + s3). Written with four scalar accumulators, LLVM's superword vectoriser may or may
not pack them into one vector register, and for several rows at once it packed them across rows (lane l of rows q
and q + 1 together: a shuffle per load). These intrinsics emit that order as vector operations directly: one
``fmul`` and one ``fadd`` per four terms, with no fast-math flag (no reassociation, no contraction into an FMA), so
every lane is the same IEEE sum as the scalar code's accumulator; on a CPU without AVX LLVM splits each vector
into two SSE2 halves, the same operations. ``tests/test_lanes.py`` holds them bit for bit to the scalar order.
"""
from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

_V4 = ir.VectorType(ir.DoubleType(), 4)
_I64 = ir.IntType(64)
_I32 = ir.IntType(32)


def _ptr(context, builder, typ, value):
    return context.make_array(typ)(context, builder, value).data


def _vload(builder, base, off):
    """The 4 floats at base[off:off+4] (8-byte aligned, as every float64 array and received frame is)."""
    return builder.load(builder.bitcast(builder.gep(base, [off]), _V4.as_pointer()), align=8)


def _reduce(builder, lane_sums, d, n4, term):
    """Per accumulator: lanes (s0..s3) of its vector, the tail terms ``term(a, k)`` for k in [4 n4, d) into s0 in
    index order, then (s0 + s1) + (s2 + s3)."""
    lanes = []
    for acc in lane_sums:
        v = builder.load(acc)
        lanes.append([cgutils.alloca_once_value(builder, builder.extract_element(v, ir.Constant(_I32, l)))
                      for l in range(4)])
    start = builder.mul(n4, ir.Constant(_I64, 4))
    with cgutils.for_range(builder, builder.sub(d, start)) as loop:
        k = builder.add(start, loop.index)
        for a, ls in enumerate(lanes):
            builder.store(builder.fadd(builder.load(ls[0]), term(a, k)), ls[0])
    out = []
    for ls in lanes:
        s = [builder.load(x) for x in ls]
        out.append(builder.fadd(builder.fadd(s[0], s[1]), builder.fadd(s[2], s[3])))
    return out


def _rows_dots(R: int):
    @intrinsic
    def rows_dots(typingctx, w, x, y, pre, pre2, row, base, xb, d):
        """pre[row + r] = w[base + r d : +d] . x[xb : xb + d] and pre2[row + r] likewise with y, r < R: the 2R dot
        products of R consecutive rows of w with the same x and y, in the fixed order (all indices uint64)."""
        sig = types.void(w, x, y, pre, pre2, row, base, xb, d)

        def codegen(context, builder, signature, args):
            wp, xp, yp, pp, p2p = (_ptr(context, builder, t, v) for t, v in zip(signature.args[:5], args[:5]))
            _, _, _, _, _, row, base, xb, d = args
            bases = [base]
            for _ in range(1, R):
                bases.append(builder.add(bases[-1], d))
            accs = [cgutils.alloca_once_value(builder, ir.Constant(_V4, [0.0] * 4)) for _ in range(2 * R)]
            n4 = builder.udiv(d, ir.Constant(_I64, 4))
            with cgutils.for_range(builder, n4) as loop:
                k = builder.mul(loop.index, ir.Constant(_I64, 4))
                X, Y = _vload(builder, xp, builder.add(xb, k)), _vload(builder, yp, builder.add(xb, k))
                for r in range(R):
                    Wr = _vload(builder, wp, builder.add(bases[r], k))
                    for acc, f in ((accs[2 * r], X), (accs[2 * r + 1], Y)):
                        builder.store(builder.fadd(builder.load(acc), builder.fmul(Wr, f)), acc)

            def term(a, k):  # accumulator a = 2 r (x) or 2 r + 1 (y)
                f = builder.load(builder.gep(yp if a % 2 else xp, [builder.add(xb, k)]))
                return builder.fmul(builder.load(builder.gep(wp, [builder.add(bases[a // 2], k)])), f)

            sums = _reduce(builder, accs, d, n4, term)
            for r in range(R):
                q = builder.add(row, ir.Constant(_I64, r))
                builder.store(sums[2 * r], builder.gep(pp, [q]))
                builder.store(sums[2 * r + 1], builder.gep(p2p, [q]))
            return context.get_dummy_value()
        return sig, codegen
    return rows_dots


rows_dots1, rows_dots2, rows_dots4 = _rows_dots(1), _rows_dots(2), _rows_dots(4)


def _blocks_sq(B: int):
    @intrinsic
    def blocks_sq(typingctx, w, W0, lo, n):
        """The B sums over [lo + b n, lo + (b + 1) n) of (w - W(0))^2, b < B, in the fixed order, each block its own
        vector of partial sums (B independent chains: a NaN or an inf propagates into its block's sum)."""
        sig = types.UniTuple(types.float64, B)(w, W0, lo, n)

        def codegen(context, builder, signature, args):
            wp, zp = (_ptr(context, builder, t, v) for t, v in zip(signature.args[:2], args[:2]))
            _, _, lo, n = args
            los = [lo]
            for _ in range(1, B):
                los.append(builder.add(los[-1], n))
            accs = [cgutils.alloca_once_value(builder, ir.Constant(_V4, [0.0] * 4)) for _ in range(B)]
            n4 = builder.udiv(n, ir.Constant(_I64, 4))
            with cgutils.for_range(builder, n4) as loop:
                k = builder.mul(loop.index, ir.Constant(_I64, 4))
                for b in range(B):
                    p = builder.add(los[b], k)
                    e = builder.fsub(_vload(builder, wp, p), _vload(builder, zp, p))
                    builder.store(builder.fadd(builder.load(accs[b]), builder.fmul(e, e)), accs[b])

            def term(b, k):
                p = builder.add(los[b], k)
                e = builder.fsub(builder.load(builder.gep(wp, [p])), builder.load(builder.gep(zp, [p])))
                return builder.fmul(e, e)

            sums = _reduce(builder, accs, n, n4, term)
            return context.make_tuple(builder, signature.return_type, sums)
        return sig, codegen
    return blocks_sq


blocks_sq1, blocks_sq2 = _blocks_sq(1), _blocks_sq(2)
