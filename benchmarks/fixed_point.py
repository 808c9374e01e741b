"""Fixed-point solvers on one batch of 256 problems, to tolerance 1e-10.

Problems: x = tanh(W x + U a_i), W symmetric of spectral radius 0.95 and small inputs, so
the map contracts slowly (factor ~0.95 near the solution), n = 32,
one a_i per problem. Prints map evaluations (max over the batch, as a batched solve
pays for the slowest sample) and wall time after warm-up, for:
neogrid_jax Anderson, neogrid_jax Picard, optimistix FixedPointIteration and jaxopt
AndersonAcceleration (if installed).

    python benchmarks/fixed_point.py
"""

import time

import jax

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts
import jax.numpy as jnp  # noqa: E402
import optimistix as optx  # noqa: E402

import neogrid_jax as ng  # noqa: E402

N, BATCH, TOL = 32, 256, 1e-10
k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
W = jax.random.normal(k1, (N, N))
W = W + W.T
W = 0.95 * W / jnp.max(jnp.abs(jnp.linalg.eigvalsh(W)))  # spectral radius 0.95
U = 0.1 * jax.random.normal(k2, (N, 4))  # small inputs: tanh near-linear, contraction ~0.95
A = jax.random.normal(k3, (BATCH, 4))


def fn(x, a):
    return jnp.tanh(W @ x + U @ a)


def timed(f, *args, repeat=5):
    out = jax.block_until_ready(f(*args))
    t = time.perf_counter()
    for _ in range(repeat):
        out = jax.block_until_ready(f(*args))
    return out, (time.perf_counter() - t) / repeat


def ours(solver):
    @jax.jit
    def run(a):
        sol = jax.vmap(lambda ai: ng.fixed_point(fn, jnp.zeros(N), ai, solver=solver))(a)
        return sol.value, sol.stats.steps

    return run


@jax.jit
def optimistix_run(a):
    solver = optx.FixedPointIteration(rtol=0.0, atol=TOL)
    sol = jax.vmap(lambda ai: optx.fixed_point(fn, solver, jnp.zeros(N), ai, max_steps=20_000))(a)
    return sol.value, sol.stats["num_steps"]


def main():
    rows = []
    ref = None
    for label, run in (
        ("neogrid_jax Anderson(m=5)", ours(ng.Anderson(rtol=0.0, atol=TOL))),
        ("neogrid_jax Picard", ours(ng.Picard(rtol=0.0, atol=TOL, max_steps=20_000))),
        ("optimistix FixedPointIteration", optimistix_run),
    ):
        (value, steps), dt = timed(run, A)
        ref = value if ref is None else ref
        rows.append((label, int(jnp.max(steps)), dt, float(jnp.max(jnp.abs(value - ref)))))
    try:
        from jaxopt import AndersonAcceleration

        aa = AndersonAcceleration(fixed_point_fun=fn, history_size=5, maxiter=20_000, tol=TOL)

        @jax.jit
        def jaxopt_run(a):
            out = jax.vmap(lambda ai: aa.run(jnp.zeros(N), ai))(a)
            return out.params, out.state.iter_num

        (value, steps), dt = timed(jaxopt_run, A)
        rows.append(
            (
                "jaxopt AndersonAcceleration(m=5)",
                int(jnp.max(steps)),
                dt,
                float(jnp.max(jnp.abs(value - ref))),
            )
        )
    except ImportError:
        print("(jaxopt not installed: skipped)")
    print(
        f"{BATCH} problems, n = {N}, contraction 0.95, tolerance {TOL:g}, device {jax.devices()[0]}"
    )
    print("| solver | map evaluations (max) | wall time (ms) | max \\|x - x_Anderson\\| |")
    print("|---|---:|---:|---:|")
    for label, steps, dt, diff in rows:
        print(f"| {label} | {steps} | {1e3 * dt:.1f} | {diff:.1e} |")


if __name__ == "__main__":
    main()
