"""The generic layer: a model written as equations gets its derivatives generated.  A
small model that is not the hexarotor (a cart-pole, no quaternion) checked against
Drake AutoDiffXd; the cache; the walkthrough of docs/adding_a_model.md."""

import re
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff

from apc_drake.nmpc import codegen

ROOT = Path(__file__).resolve().parents[1]


def cart_pole() -> codegen.ModelDefinition:
    """A cart-pole: x = [s, th, s_dot, th_dot], u = [force], p = [m_c, m_p, l, g]."""
    s, th, sd, thd = sp.symbols("s th sd thd", real=True)
    F = sp.Symbol("F", real=True)
    mc, mp, l, g = sp.symbols("mc mp l g", positive=True)
    den = mc + mp * sp.sin(th) ** 2
    sdd = (F + mp * sp.sin(th) * (l * thd ** 2 + g * sp.cos(th))) / den
    thdd = (-F * sp.cos(th) - mp * l * thd ** 2 * sp.cos(th) * sp.sin(th)
            - (mc + mp) * g * sp.sin(th)) / (l * den)
    x = sp.Matrix([s, th, sd, thd])
    ref = sp.Matrix(sp.symbols("r0:2", real=True))
    residual = sp.Matrix([s - ref[0], sp.cos(th) - ref[1], thd * sd])
    return codegen.ModelDefinition("cart_pole", x, sp.Matrix([F]), sp.Matrix([mc, mp, l, g]),
                                   ref, sp.Matrix([sd, thd, sdd, thdd]), residual)


@pytest.fixture(scope="module")
def compiled(tmp_path_factory):
    import os
    old = os.environ.get("APC_DRAKE_CACHE")
    os.environ["APC_DRAKE_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    try:
        yield codegen.compile_model("cart_pole", cart_pole, sources=(codegen,))
    finally:
        if old is None:
            del os.environ["APC_DRAKE_CACHE"]
        else:
            os.environ["APC_DRAKE_CACHE"] = old


def test_generated_sensitivities_of_another_model_match_autodiff(compiled):
    rng = np.random.default_rng(2)
    f, res = codegen.generic_functions(cart_pole())
    p = np.array([1.0, 0.3, 0.5, 9.81])
    Xs = rng.normal(size=(5, 4))
    Us = rng.normal(size=(5, 1))
    Xn, Ax, Bu = np.empty((5, 4)), np.empty((5, 4, 4)), np.empty((5, 4, 1))
    compiled.rk4_steps(Xs, Us, 0.05, p, True, Xn, Ax, Bu)
    r, C = np.zeros((5, 3)), np.zeros((5, 3, 4))
    refs = rng.normal(size=(5, 2))
    compiled.residuals(Xs, refs, p, r, C)
    for i in range(5):
        ad = InitializeAutoDiff(np.r_[Xs[i], Us[i]])[:, 0]
        xn = codegen.rk4_generic(f, ad[:4], ad[4:], p, 0.05)
        np.testing.assert_allclose(ExtractValue(xn)[:, 0], Xn[i], rtol=1e-13, atol=1e-13)
        G = ExtractGradient(xn)
        np.testing.assert_allclose(Ax[i], G[:, :4], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(Bu[i], G[:, 4:], rtol=1e-10, atol=1e-12)
        ra = np.array(res(ad[:4], refs[i], p))
        np.testing.assert_allclose(r[i], ExtractValue(ra)[:, 0], rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(C[i], ExtractGradient(ra)[:, :4], rtol=1e-10, atol=1e-12)
    # the roll-out is the same steps one after the other
    Xr = np.empty((6, 4))
    compiled.rollout(Xs[0], Us, 0.05, p, Xr)
    x = Xs[:1].copy()
    for k in range(5):
        x1 = np.empty((1, 4))
        compiled.rk4_steps(x, Us[k:k + 1], 0.05, p, False, x1, Ax, Bu)
        np.testing.assert_array_equal(Xr[k + 1], x1[0])
        x = x1


def test_the_generated_module_is_cached_by_its_definition(compiled):
    import os
    folder = Path(os.environ["APC_DRAKE_CACHE"]) / "codegen"
    files = sorted(folder.glob("cart_pole_*.py"))
    assert len(files) == 1
    assert codegen.compile_model("cart_pole", cart_pole, sources=(codegen,)) is compiled
    assert compiled in codegen.loaded_modules()
    # residual rows: a different variant, with the other rows left alone
    rows_only = codegen.compile_model("cart_pole", cart_pole, sources=(codegen,), rows=(0,))
    assert rows_only is not compiled and len(sorted(folder.glob("cart_pole_*.py"))) == 2
    r, C = np.full((1, 3), 7.0), np.zeros((1, 3, 4))
    rows_only.residuals(np.zeros((1, 4)), np.array([[0.5, 0.0]]), np.ones(4), r, C)
    np.testing.assert_array_equal(r, [[-0.5, 7.0, 7.0]])


def test_a_residual_that_depends_on_an_input_is_refused():
    model = cart_pole()
    bad = codegen.ModelDefinition("bad", model.x, model.u, model.p, model.ref, model.xdot,
                                  model.residual.col_join(model.u))
    with pytest.raises(ValueError, match="the residual depends on .'F'."):
        codegen.generate(bad)


def test_the_walkthrough_model_generates():
    """The model file of docs/adding_a_model.md builds and its generated code parses."""
    text = (ROOT / "docs" / "adding_a_model.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    namespace = {"__name__": "my_model"}
    sys.modules["my_model"] = types.ModuleType("my_model")
    try:
        exec(compile(code, "my_model.py", "exec"), namespace)
    finally:
        del sys.modules["my_model"]
    model = namespace["definition"]()
    assert len(model.x) == 22 and len(model.p) == 58 + 4
    source = codegen.generate(model, rows=range(12))
    compile(source, "generated.py", "exec")
    assert "def rk4_steps" in source and "def dynamics_jacobian" in source
