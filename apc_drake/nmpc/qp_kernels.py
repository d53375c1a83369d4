"""Small compiled kernels shared by the QP's two methods (:mod:`apc_drake.nmpc.active_set`
and :mod:`apc_drake.nmpc.interior`): the clock of their deadlines, the product with the
stacked bound rows, and a Cholesky factorization with its solve for the 6 x 6 stage
Hessians, and the triangular solves of the Riccati feedback with it."""

from __future__ import annotations

import time

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

_CLOCK_MONOTONIC = time.CLOCK_MONOTONIC


@intrinsic
def monotonic(typingctx):
    """``time.monotonic()`` inside compiled code (libc's ``clock_gettime`` on
    ``CLOCK_MONOTONIC``, the clock of Python's ``time.monotonic``), declared as an
    external symbol so that numba can cache the functions that call it."""
    def codegen(context, builder, signature, args):
        i32, i64, f64 = ir.IntType(32), ir.IntType(64), ir.DoubleType()
        timespec = ir.ArrayType(i64, 2)       # struct timespec {time_t; long} on LP64
        ts = cgutils.alloca_once(builder, timespec)
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(i32, [i32, timespec.as_pointer()]),
            "clock_gettime")
        builder.call(fn, [ir.Constant(i32, _CLOCK_MONOTONIC), ts])
        sec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 0))
        nsec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 1))
        return builder.fadd(builder.sitofp(sec, f64),
                            builder.fmul(builder.sitofp(nsec, f64), ir.Constant(f64, 1e-9)))
    return types.float64(), codegen


@njit(cache=True, error_model="numpy")
def a_times(x, N, nu, h, out):
    """out = [A_t; I] x: the thrust rows (cumulative sums per rotor), then x."""
    n = N * nu
    for i in range(nu):
        acc = 0.0
        for k in range(N):
            acc += h * x[k * nu + i]
            out[k * nu + i] = acc
    for j in range(n):
        out[n + j] = x[j]


@njit(cache=True, error_model="numpy")
def _cholesky(S, n, L):
    """Lower Cholesky factor of the leading n x n block of S into L; False if not PD."""
    for j in range(n):
        s = S[j, j]
        for p in range(j):
            s -= L[j, p] * L[j, p]
        if not s > 0.0:
            return False
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            s = S[i, j]
            for p in range(j):
                s -= L[i, p] * L[j, p]
            L[i, j] = s / L[j, j]
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True, error_model="numpy")
def _chol_solve(L, n, b):
    """Solve (L L') y = b in place (first n entries of b)."""
    for i in range(n):
        s = b[i]
        for p in range(i):
            s -= L[i, p] * b[p]
        b[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for p in range(i + 1, n):
            s -= L[p, i] * b[p]
        b[i] = s / L[i, i]


@njit(cache=True, error_model="numpy")
def _solve_rows(L, n, W, X):
    """The two triangular solves of a Riccati feedback, all columns at once: with ``L``
    the lower Cholesky factor of the leading n x n block of ``R``, ``W <- L^-1 W`` in
    place (its first n rows) and ``X = L^-T W``, so that ``X = R^-1 W`` of the ``W``
    given and ``W' W`` is the cost-to-go's reduction ``W0' R^-1 W0``."""
    m = W.shape[1]
    for s in range(n):
        for t in range(s):
            c = L[s, t]
            for b in range(m):
                W[s, b] -= c * W[t, b]
        c = 1.0 / L[s, s]
        for b in range(m):
            W[s, b] *= c
    for s in range(n - 1, -1, -1):
        for b in range(m):
            X[s, b] = W[s, b]
        for t in range(s + 1, n):
            c = L[t, s]
            for b in range(m):
                X[s, b] -= c * X[t, b]
        c = 1.0 / L[s, s]
        for b in range(m):
            X[s, b] *= c
