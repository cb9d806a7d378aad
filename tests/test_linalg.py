"""fitting.linalg: the solvers' small linear algebra, without LAPACK.

Checked against hand-derived factors, against Gauss-Jordan elimination with partial
pivoting written here in plain Python floats (not NumPy's or jaxlib's LAPACK), and against
the mechanism it exists for: jaxlib's batched LAPACK kernels on several CPU devices in one
process hung (a subprocess runs the same batch sizes through the replacement), and the
compiled batched solvers contain no LAPACK call.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

from fitting import linalg

sys.path.insert(0, os.path.dirname(__file__))
import scenes as ts  # noqa: E402


def gauss_jordan(a, b):
    """x with a x = b by Gauss-Jordan elimination with partial pivoting, in Python floats."""
    n = len(a)
    m = [[float(a[i][j]) for j in range(n)] + [float(b[i])] for i in range(n)]
    for col in range(n):
        pivot = max(range(col, n), key=lambda r: abs(m[r][col]))
        m[col], m[pivot] = m[pivot], m[col]
        for r in range(n):
            if r != col:
                f = m[r][col] / m[col][col]
                m[r] = [x - f * y for x, y in zip(m[r], m[col])]
    return np.array([m[i][n] / m[i][i] for i in range(n)])


def random_spd(rng, p, cond=1e3):
    q, _ = np.linalg.qr(rng.normal(size=(p, p)))
    return (q * np.geomspace(1.0, cond, p)) @ q.T


def test_cholesky_hand_derived(x64):
    # the classic 3x3 example: L = [[2, 0, 0], [6, 1, 0], [-8, 5, 3]]
    a = np.array([[4.0, 12, -16], [12, 37, -43], [-16, -43, 98]])
    np.testing.assert_allclose(np.asarray(linalg.cholesky(jnp.asarray(a))),
                               [[2, 0, 0], [6, 1, 0], [-8, 5, 3]], atol=1e-12)
    # a x = b with x = (1, -2, 3): b = a @ x worked by hand
    b = np.array([4 - 24 - 48, 12 - 74 - 129, -16 + 86 + 294])
    np.testing.assert_allclose(np.asarray(linalg.spd_solve(jnp.asarray(a), jnp.asarray(b))),
                               [1, -2, 3], rtol=1e-12)
    assert float(linalg.spd_solve(jnp.array([[2.0]]), jnp.array([3.0]))[0]) == 1.5


@pytest.mark.parametrize("p", [2, 5, 11, 30])
def test_spd_solve_matches_gauss_jordan(p, x64):
    rng = np.random.default_rng(p)
    a = np.stack([random_spd(rng, p) for _ in range(4)])
    b = rng.normal(size=(4, p))
    got = np.asarray(jax.jit(jax.vmap(linalg.spd_solve))(jnp.asarray(a), jnp.asarray(b)))
    for i in range(4):
        ref = gauss_jordan(a[i], b[i])
        # cond 1e3: the error bound is ~cond * eps relative to |x|
        np.testing.assert_allclose(got[i], ref, rtol=0, atol=1e-11 * np.abs(ref).max())
        low = np.asarray(linalg.cholesky(jnp.asarray(a[i])))
        assert np.all(np.triu(low, 1) == 0) and np.all(np.diag(low) > 0)
        np.testing.assert_allclose(low @ low.T, a[i], atol=1e-12 * np.abs(a[i]).max())


def test_spd_solve_float32():
    rng = np.random.default_rng(3)
    a, b = random_spd(rng, 11, cond=1e2), rng.normal(size=11)
    got = np.asarray(linalg.spd_solve(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
    assert got.dtype == np.float32
    ref = gauss_jordan(a, b)
    np.testing.assert_allclose(got, ref, atol=1e2 * 1e2 * 1.2e-7 * np.abs(ref).max())


def test_not_positive_definite_gives_nan(x64):
    a = jnp.array([[1.0, 2.0], [2.0, 1.0]])  # eigenvalues 3 and -1
    assert np.all(np.isnan(np.asarray(linalg.spd_solve(a, jnp.array([1.0, 1.0])))))


def test_normal_lstsq_matches_least_squares_and_zero_columns(x64):
    rng = np.random.default_rng(5)
    a = rng.normal(size=(200, 6)) * np.array([0.1, 1.0, 10.0, 1.0, 3.0, 0.5])
    x_true = rng.normal(size=6)
    b = a @ x_true + 1e-3 * rng.normal(size=200)
    # the least-squares solution from the normal equations solved by Gauss-Jordan (float64)
    ref = gauss_jordan(a.T @ a, a.T @ b)
    got = np.asarray(linalg.normal_lstsq(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(got, ref, rtol=1e-9)
    # a zero column (a coefficient the image does not see) gets 0, the others are unchanged
    a0 = np.concatenate([a[:, :2], np.zeros((200, 1)), a[:, 2:]], axis=1)
    got0 = np.asarray(linalg.normal_lstsq(jnp.asarray(a0), jnp.asarray(b)))
    assert got0[2] == 0.0
    np.testing.assert_allclose(np.delete(got0, 2), ref, rtol=1e-9)


def test_plain_cholesky_in_lineax_normal_is_least_squares(x64):
    rng = np.random.default_rng(9)
    a, b = rng.normal(size=(40, 7)), rng.normal(size=40)
    op = lx.MatrixLinearOperator(jnp.asarray(a))
    sol = lx.linear_solve(op, jnp.asarray(b), lx.Normal(linalg.PlainCholesky()))
    np.testing.assert_allclose(np.asarray(sol.value), gauss_jordan(a.T @ a, a.T @ b), rtol=1e-10)
    with pytest.raises(ValueError):
        linalg.PlainCholesky().init(op, {})  # not square, not tagged positive definite


SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    from jax.sharding import Mesh, PartitionSpec as P
    from fitting import linalg
    mesh = Mesh(np.array(jax.devices()), ("b",))
    def run(fn, *xs):
        f = jax.jit(jax.shard_map(jax.vmap(fn), mesh=mesh, in_specs=P("b"), out_specs=P("b")))
        for _ in range(300):
            out = np.asarray(f(*xs))
        return out
    rng = np.random.default_rng(0)
    a = rng.normal(size=(256, 100, 30))
    gram = np.einsum("bni,bnj->bij", a, a)
    x = run(linalg.spd_solve, gram, a[:, 0])
    assert np.allclose(np.einsum("bij,bj->bi", gram, x), a[:, 0])
    a = rng.normal(size=(6, 1728, 9))
    x = run(linalg.normal_lstsq, a, a[:, :, 0])
    assert np.allclose(x[:, 0], 1) and np.allclose(x[:, 1:], 0, atol=1e-9)
    print("OK", len(jax.devices()))
""")


def test_batched_solves_on_two_cpu_devices_finish(tmp_path):
    """The sizes at which jaxlib's batched potrf (256 matrices 30x30) and geqrf/gesdd (6
    of 1728x9, `jnp.linalg.lstsq`) hung on 2 simulated CPU devices, through the
    replacements: they must finish, and right."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_ENABLE_X64="1", TF_CPP_MIN_LOG_LEVEL="3", JAX_PLATFORMS="cpu")
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    proc = subprocess.run([sys.executable, str(script)], env=env, capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split()[-2:] == ["OK", "2"]


@pytest.mark.parametrize("solver", [pytest.param("lm", marks=pytest.mark.slow),
                                    pytest.param("gauss-newton", marks=pytest.mark.slow),
                                    pytest.param("dogleg", marks=pytest.mark.slow)])
def test_batched_solvers_make_no_lapack_call(tmp_path, solver):
    from diffphong.scene import load_scene
    from fitting import batch

    mesh = {"ico.obj": ts.icosphere(1)}
    path = ts.write_scene(tmp_path, ts.scene_dict([("ico.obj", ts.material())], width=12,
                                                  height=10), mesh)
    scene = load_scene(path)
    targets = [np.full((10, 12, 3), 0.3), np.full((10, 12, 3), 0.4)]
    prepared = batch.prepare_problems([scene, scene], targets, "diffuse,specular,shininess")
    config = batch._config(solver, 20, 1e-8, 1e-10, True)
    devices = batch.problem_mesh()
    args = jax.device_put(batch._rows((prepared.problems, prepared.theta0), 0, 2))
    fn, _ = batch._compiled(devices, config, *args)
    calls = [line.strip()[:300] for line in fn.as_text().splitlines()
             if 'custom_call_target="lapack' in line]
    assert not calls, calls
