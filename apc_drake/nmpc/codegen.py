"""Derivatives of a prediction model, generated: SymPy -> common subexpressions -> numba.

A prediction model (one module in :mod:`apc_drake.nmpc.models`) gives its equations as
SymPy expressions: continuous dynamics ``xdot = f(x, u, p)`` and the cost residual
``r(x, ref, p)``.  :func:`compile_model` differentiates them symbolically (the
Jacobians ``df/dx``, ``df/du``, ``dr/dx``), eliminates common subexpressions
(``sympy.cse``), prints the result as Python and compiles it with numba, together
with the model-independent RK4 step with forward sensitivities (:data:`_TEMPLATE`):

    k_i = f(x_i, u),  S_i = dk_i/dx = A_i (I + c_i h S_{i-1}),  T_i = B_i + c_i h A_i T_{i-1}
    x+  = x + h/6 (k1 + 2 k2 + 2 k3 + k4),  dx+/dx = I + h/6 (S1 + 2 S2 + 2 S3 + S4)

(the products use the constant sparsity of ``A_i``), then the renormalization of a unit
quaternion block, if the model has one, with its exact derivative.

The generated module is written once per model definition to the cache directory
(``APC_DRAKE_CACHE``, default ``~/.cache/apc_drake``), named by a hash of the model's
source, this file and the SymPy version; numba caches its machine code next to it.  So
SymPy runs only when a model changes, and a process that finds the module compiles
nothing.  Why SymPy + numba (measured in ``benchmarks/bench_rti.py``): the generated
kernels run in the same compiled loop as the rest of the RTI, with no per-call overhead
of a foreign function interface, and need no C compiler at run time.
"""

from __future__ import annotations

import dataclasses as dc
import hashlib
import importlib.util
import inspect
import os
import sys
from pathlib import Path

import numpy as np

_MODULES: dict = {}


@dc.dataclass(frozen=True)
class ModelDefinition:
    """A prediction model as equations (SymPy): ``x`` (nx symbols), ``u`` (nu), ``p``
    (parameters, one vector), ``ref`` (reference of one node), ``xdot`` (nx expressions,
    the continuous dynamics), ``residual`` (the cost residual of one node) and
    ``unit_quaternion``: the first index of a 4-block renormalized after every step
    (-1: none)."""

    name: str
    x: object
    u: object
    p: object
    ref: object
    xdot: object
    residual: object
    unit_quaternion: int = -1


def generic_functions(model: ModelDefinition):
    """The model's equations as plain Python, for any scalar type (Drake's
    ``AutoDiffXd`` included): ``(f(x, u, p), r(x, ref, p))``, each returning a list.  No
    derivative is generated here: the tests differentiate these with AutoDiffXd, and
    the NLP of the tests solves the OCP with them."""
    import pydrake.math
    import sympy as sp

    # Drake's math functions take floats, AutoDiffXd and symbolic Expressions alike
    drake = {name: getattr(pydrake.math, name) for name in (
        "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh", "exp",
        "log", "sqrt", "abs", "pow") if hasattr(pydrake.math, name)}
    x, u, p, ref = (list(model.x), list(model.u), list(model.p), list(model.ref))
    f = sp.lambdify([x, u, p], list(model.xdot), modules=[drake, "math"], cse=True)
    r = sp.lambdify([x, ref, p], list(model.residual), modules=[drake, "math"], cse=True)
    return f, r


def rk4_generic(f, x, u, p, h: float, quaternion: int = -1):
    """One RK4 step of ``f`` (from :func:`generic_functions`) for one state, any scalar
    type, with the quaternion block at ``quaternion`` renormalized (as the generated
    :func:`rk4_steps`)."""
    def F(z):
        return np.array(f(z, u, p), dtype=z.dtype)

    k1 = F(x)
    k2 = F(x + 0.5 * h * k1)
    k3 = F(x + 0.5 * h * k2)
    k4 = F(x + h * k3)
    xn = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    if quaternion >= 0:
        q = xn[quaternion:quaternion + 4]
        xn = xn.copy()
        xn[quaternion:quaternion + 4] = q / np.sqrt(q @ q)
    return xn


def loaded_modules() -> list:
    """The generated modules this process has loaded."""
    return list(_MODULES.values())


def cache_dir() -> Path:
    return Path(os.environ.get("APC_DRAKE_CACHE", Path.home() / ".cache" / "apc_drake"))


def compile_model(name: str, build, sources=(), rows=None):
    """The compiled module of the model ``build()`` returns (a :class:`ModelDefinition`),
    generated on the first use of this definition and cached on disk.  ``sources``:
    the modules whose text defines the model (their hash names the cached module);
    ``rows``: the residual rows the cost uses (the others are not generated and read
    0; None: all)."""
    import sympy

    texts = [inspect.getsource(sys.modules[__name__])]
    texts += [inspect.getsource(m) for m in sources]
    rows = None if rows is None else tuple(int(i) for i in rows)
    digest = hashlib.sha256("\n".join(texts + [sympy.__version__, np.__version__, repr(rows)])
                            .encode()).hexdigest()[:16]
    key = f"{name}_{digest}"
    if key in _MODULES:
        return _MODULES[key]
    folder = cache_dir() / "codegen"
    path = folder / f"{key}.py"
    if not path.is_file():
        text = generate(build(), rows)
        folder.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)              # whole, even with processes racing
    spec = importlib.util.spec_from_file_location(f"apc_drake_generated_{key}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module      # numba's cache finds the module by its name
    spec.loader.exec_module(module)
    _MODULES[key] = module
    return module


def _assignments(exprs, printer, out_names):
    """CSE of a list of (output name, index tuple, expression); Python lines."""
    import sympy as sp

    replacements, reduced = sp.cse([e for _, _, e in exprs],
                                   symbols=sp.numbered_symbols("t"))
    lines = [f"    {printer.doprint(s)} = {printer.doprint(v)}" for s, v in replacements]
    for (name, index, _), e in zip(exprs, reduced):
        idx = ", ".join(str(i) for i in index)
        lines.append(f"    {name}[{idx}] = {printer.doprint(e)}")
    return lines


def _unpack(vector_name, symbols, used):
    return [f"    {s} = {vector_name}[{i}]" for i, s in enumerate(symbols) if s in used]


def generate(model: ModelDefinition, rows=None) -> str:
    """The Python source of the compiled module of ``model`` (residual ``rows`` only)."""
    import sympy as sp
    from sympy.printing.pycode import PythonCodePrinter

    printer = PythonCodePrinter({"fully_qualified_modules": True, "standard": "python3"})
    # the model's symbols renamed so that no name of theirs meets the generated code's
    names = {}
    for prefix, group in (("x", model.x), ("u", model.u), ("p", model.p),
                          ("ref", model.ref)):
        for i, s in enumerate(group):
            names[s] = sp.Symbol(f"_{prefix}{i}", real=True)
    x, u, p, ref = ([names[s] for s in g] for g in (model.x, model.u, model.p, model.ref))
    f = sp.Matrix(model.xdot).xreplace(names)
    r = sp.Matrix(model.residual).xreplace(names)
    if len(names) != len(model.x) + len(model.u) + len(model.p) + len(model.ref):
        raise ValueError(f"model {model.name!r}: a symbol appears twice among x, u, p, ref")
    X, U, P, REF = (set(g) for g in (model.x, model.u, model.p, model.ref))
    for what, expr, allowed in (("dynamics", sp.Matrix(model.xdot), X | U | P),
                                ("residual", sp.Matrix(model.residual), X | REF | P)):
        extra = expr.free_symbols - allowed
        if extra:
            raise ValueError(f"model {model.name!r}: the {what} depends on "
                             f"{sorted(map(str, extra))}, which are not among its arguments")
    nx, nu, nr = len(x), len(u), len(r)
    A = f.jacobian(x)
    B = f.jacobian(u)
    C = r.jacobian(x)
    a_nz = [(i, j) for i in range(nx) for j in range(nx) if A[i, j] != 0]
    b_nz = [(i, j) for i in range(nx) for j in range(nu) if B[i, j] != 0]
    rows = range(nr) if rows is None else rows
    c_nz = [(i, j) for i in rows for j in range(nx) if C[i, j] != 0]

    def body(exprs):
        used = set().union(*(e.free_symbols for _, _, e in exprs)) if exprs else set()
        return (_unpack("x", x, used) + _unpack("u", u, used) + _unpack("p", p, used)
                + _unpack("ref", ref, used) + _assignments(exprs, printer, None))

    f_exprs = [("xdot", (i,), f[i]) for i in range(nx)]
    fj_exprs = (f_exprs + [("A", ij, A[ij]) for ij in a_nz]
                + [("B", ij, B[ij]) for ij in b_nz])
    r_exprs = [("r", (i,), r[i]) for i in rows]
    rj_exprs = r_exprs + [("C", ij, C[ij]) for ij in c_nz]
    head = ["# generated by apc_drake.nmpc.codegen from the model definition "
            f"{model.name!r}; do not edit", "import math", "import numpy as np",
            "from numba import njit", "",
            f"NX = {nx}", f"NU = {nu}", f"NR = {nr}", f"NREF = {len(ref)}",
            f"NP = {len(p)}", f"QUATERNION = {int(model.unit_quaternion)}",
            f"A_ROWS = np.array({[i for i, _ in a_nz]!r}, dtype=np.int64)",
            f"A_COLS = np.array({[j for _, j in a_nz]!r}, dtype=np.int64)",
            f"B_ROWS = np.array({[i for i, _ in b_nz]!r}, dtype=np.int64)",
            f"B_COLS = np.array({[j for _, j in b_nz]!r}, dtype=np.int64)",
            f"C_ROWS = np.array({[i for i, _ in c_nz]!r}, dtype=np.int64)",
            f"C_COLS = np.array({[j for _, j in c_nz]!r}, dtype=np.int64)", ""]
    deco = '@njit(cache=True, error_model="numpy")'
    out = head
    out += [deco, "def dynamics_jacobian(x, u, p, xdot, A, B):",
            '    """f and its Jacobians; writes only the structural nonzeros of A, B."""']
    out += body(fj_exprs) + [""]
    out += [deco, "def residual_jacobian(x, ref, p, r, C):",
            '    """The residual and dr/dx; writes only the structural nonzeros of C."""']
    out += body(rj_exprs) + ["    return", ""]
    text = "\n".join(out) + "\n" + _TEMPLATE
    return text


_TEMPLATE = '''
@njit(cache=True, error_model="numpy")
def _copy2(src, dst):
    """dst[:, :] = src, as loops: numba's slice assignment from an array compiles its
    shape-mismatch error message (string formatting), seconds of compile time."""
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            dst[i, j] = src[i, j]


@njit(cache=True, error_model="numpy")
def _sparse_product(A, S, c, out):
    """out += c * A @ S over the structural nonzeros of A (A_ROWS, A_COLS)."""
    m = S.shape[1]
    for e in range(A_ROWS.shape[0]):
        i = A_ROWS[e]
        v = c * A[i, A_COLS[e]]
        for j in range(m):
            out[i, j] += v * S[A_COLS[e], j]


def _writable(a):
    """``a`` itself, or a copy where it is read-only: a read-only array is another numba
    type, and every kernel (with the generated functions it calls) would be compiled
    once more for it."""
    return a if a.flags.writeable else a.copy()


def rk4_steps(Xs, Us, h, p, jac, Xn, Ax, Bu):
    """One RK4 step (input held) per row of Xs (n, NX), Us (n, NU) into Xn, and with
    ``jac`` its sensitivities Ax (n, NX, NX) = dXn/dx and Bu (n, NX, NU) = dXn/du; the
    quaternion block (if any) renormalized, with its derivative."""
    _rk4_steps(_writable(Xs), _writable(Us), float(h), _writable(p), bool(jac), Xn, Ax, Bu)


def rollout(x0, Us, h, p, Xs):
    """The state rolled out from ``x0`` under the inputs ``Us`` (N, NU), one
    :func:`rk4_steps` step per row: fills ``Xs`` (N+1, NX)."""
    _rollout(_writable(x0), _writable(Us), float(h), _writable(p), Xs)


def residuals(Xs, refs, p, r, C):
    """The residual of every node into r (n, NR) and dr/dx into C (n, NR, NX); entries
    off the generated rows and the structural nonzeros are left as they are (zero them
    once)."""
    _residuals(_writable(Xs), _writable(refs), _writable(p), r, C)


# The kernels: one numba signature each (the wrappers above pass writable C arrays,
# floats and a bool), so that the generated functions are compiled once.
@njit(cache=True, error_model="numpy")
def _rk4_steps(Xs, Us, h, p, jac, Xn, Ax, Bu):
    n = Xs.shape[0]
    k1 = np.empty(NX)
    k2 = np.empty(NX)
    k3 = np.empty(NX)
    k4 = np.empty(NX)
    xs = np.empty(NX)
    A = np.zeros((NX, NX))
    B = np.zeros((NX, NU))
    S1 = np.zeros((NX, NX))
    S2 = np.zeros((NX, NX))
    S3 = np.zeros((NX, NX))
    S4 = np.zeros((NX, NX))
    T1 = np.zeros((NX, NU))
    T2 = np.zeros((NX, NU))
    T3 = np.zeros((NX, NU))
    T4 = np.zeros((NX, NU))
    N4 = np.empty((4, 4))
    tmp = np.empty(4)
    for k in range(n):
        x = Xs[k]
        u = Us[k]
        if jac:
            dynamics_jacobian(x, u, p, k1, A, B)
            _copy2(A, S1)
            _copy2(B, T1)
            for i in range(NX):
                xs[i] = x[i] + 0.5 * h * k1[i]
            dynamics_jacobian(xs, u, p, k2, A, B)
            _copy2(A, S2)
            _copy2(B, T2)
            _sparse_product(A, S1, 0.5 * h, S2)
            _sparse_product(A, T1, 0.5 * h, T2)
            for i in range(NX):
                xs[i] = x[i] + 0.5 * h * k2[i]
            dynamics_jacobian(xs, u, p, k3, A, B)
            _copy2(A, S3)
            _copy2(B, T3)
            _sparse_product(A, S2, 0.5 * h, S3)
            _sparse_product(A, T2, 0.5 * h, T3)
            for i in range(NX):
                xs[i] = x[i] + h * k3[i]
            dynamics_jacobian(xs, u, p, k4, A, B)
            _copy2(A, S4)
            _copy2(B, T4)
            _sparse_product(A, S3, h, S4)
            _sparse_product(A, T3, h, T4)
        else:       # (one generated function: its Jacobian entries are cheap)
            dynamics_jacobian(x, u, p, k1, A, B)
            for i in range(NX):
                xs[i] = x[i] + 0.5 * h * k1[i]
            dynamics_jacobian(xs, u, p, k2, A, B)
            for i in range(NX):
                xs[i] = x[i] + 0.5 * h * k2[i]
            dynamics_jacobian(xs, u, p, k3, A, B)
            for i in range(NX):
                xs[i] = x[i] + h * k3[i]
            dynamics_jacobian(xs, u, p, k4, A, B)
        h6 = h / 6.0
        for i in range(NX):
            Xn[k, i] = x[i] + h6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        if jac:
            for i in range(NX):
                for j in range(NX):
                    Ax[k, i, j] = h6 * (S1[i, j] + 2.0 * S2[i, j] + 2.0 * S3[i, j] + S4[i, j])
                Ax[k, i, i] += 1.0
                for j in range(NU):
                    Bu[k, i, j] = h6 * (T1[i, j] + 2.0 * T2[i, j] + 2.0 * T3[i, j] + T4[i, j])
        if QUATERNION >= 0:
            q0 = QUATERNION
            norm = 0.0
            for i in range(4):
                norm += Xn[k, q0 + i] * Xn[k, q0 + i]
            norm = math.sqrt(norm)
            for i in range(4):
                Xn[k, q0 + i] /= norm
            if jac:
                # d(q/|q|)/dq = (I - qn qn') / |q|
                for i in range(4):
                    for j in range(4):
                        N4[i, j] = ((1.0 if i == j else 0.0) - Xn[k, q0 + i] * Xn[k, q0 + j]) / norm
                for j in range(NX):
                    for i in range(4):
                        tmp[i] = 0.0
                        for l in range(4):
                            tmp[i] += N4[i, l] * Ax[k, q0 + l, j]
                    for i in range(4):
                        Ax[k, q0 + i, j] = tmp[i]
                for j in range(NU):
                    for i in range(4):
                        tmp[i] = 0.0
                        for l in range(4):
                            tmp[i] += N4[i, l] * Bu[k, q0 + l, j]
                    for i in range(4):
                        Bu[k, q0 + i, j] = tmp[i]


@njit(cache=True, error_model="numpy")
def _rollout(x0, Us, h, p, Xs):
    unused = np.empty((1, 1, 1))
    no_jacobian = Us.shape[0] < 0       # False, but not a literal: _rk4_steps's own type
    for i in range(x0.shape[0]):
        Xs[0, i] = x0[i]
    for k in range(Us.shape[0]):
        _rk4_steps(Xs[k:k + 1], Us[k:k + 1], h, p, no_jacobian, Xs[k + 1:k + 2], unused,
                   unused)


@njit(cache=True, error_model="numpy")
def _residuals(Xs, refs, p, r, C):
    for k in range(Xs.shape[0]):
        residual_jacobian(Xs[k], refs[k], p, r[k], C[k])


def warm_up():
    """Compile (or load from numba's cache) every kernel of this module."""
    Xs = np.zeros((2, NX))
    if QUATERNION >= 0:
        Xs[:, QUATERNION] = 1.0
    Us = np.zeros((2, NU))
    p = np.ones(NP)
    rk4_steps(Xs, Us, 0.1, p, True, np.empty((2, NX)), np.empty((2, NX, NX)),
              np.empty((2, NX, NU)))
    rollout(Xs[0], Us, 0.1, p, np.empty((3, NX)))
    refs = np.zeros((2, NREF))
    residuals(Xs, refs, p, np.zeros((2, NR)), np.zeros((2, NR, NX)))
'''
