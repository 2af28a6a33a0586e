"""The training step of `ofm bench train-step`, in JAX, as the baseline of its ratio.

DESIGN §10 gives a JAX (jit + vmap) figure for this step, measured on the designers' machine. This
script measures the same step on the machine at hand, so that `ofm bench train-step` can be
compared with it in one shell:

    python3 -m venv /tmp/jaxenv && /tmp/jaxenv/bin/pip install jax
    /tmp/jaxenv/bin/python reference/jax_train_step.py          # prints one JSON object
    target/release/ofm bench train-step

The step is the issue's: 10 members, each an MLP 16 -> 64 with ReLU whose input is the 2 observed
features and the object's 2-d latent, the latent re-injected before every layer (1430 parameters);
a Gaussian head with sigma = 0.1 + e^s; each member its own minibatch of 16 of the 1000 data points
(20 objects), 10 reparameterised latent samples per datum; the minibatch ELBO of DESIGN §1 with the
analytic KL; Adam on every member's theta (lr 1e-3) and on q(Z) (lr 1e-2). Everything is `float32`,
JAX's default, as ofm's throwing model runs its batched passes. The whole step, random draws
included, is one jit-compiled function, timed as ofm times its step (see `main`).
"""

import argparse
import json
import math
import os
import statistics
import time

import jax
import jax.numpy as jnp

MEMBERS = 10
BATCH = 16
SAMPLES = 10
OBJECTS = 20
DATA = 1000
LATENT = 2
OBSERVED = 2
WIDTHS = (16, 64)
MIN_SCALE = 0.1


def init_member(key):
    """He-uniform weights, zero biases, for [x, z] -> 16 -> 64 -> (mu, s) with z re-injected."""
    sizes = []
    fan_in = OBSERVED + LATENT
    for width in WIDTHS:
        sizes.append((fan_in, width))
        fan_in = width + LATENT
    sizes.append((fan_in, 2))
    params = []
    for (n_in, n_out), k in zip(sizes, jax.random.split(key, len(sizes))):
        bound = jnp.sqrt(6.0 / n_in)
        params.append((jax.random.uniform(k, (n_in, n_out), minval=-bound, maxval=bound),
                       jnp.zeros(n_out)))
    return params


def member_output(params, x, z):
    """(mu, s) of one member for rows x (n, 2) and their latents z (n, 2)."""
    h = x
    for w, b in params[:-1]:
        h = jax.nn.relu(jnp.concatenate([h, z], axis=-1) @ w + b)
    w, b = params[-1]
    out = jnp.concatenate([h, z], axis=-1) @ w + b
    return out[:, 0], out[:, 1]


def gaussian_nll(y, mu, s):
    sigma = MIN_SCALE + jnp.exp(s)
    return 0.5 * ((y - mu) / sigma) ** 2 + jnp.log(sigma) + 0.5 * jnp.log(2.0 * jnp.pi)


def member_loss(params, q_mean, q_log_std, x, y, obj, idx, eps):
    """(N/|B|) sum over the batch of (1/S) sum over samples of -log p(y | x, z, theta_m)."""
    xb = jnp.repeat(x[idx], SAMPLES, axis=0)
    yb = jnp.repeat(y[idx], SAMPLES, axis=0)
    ob = jnp.repeat(obj[idx], SAMPLES, axis=0)
    z = q_mean[ob] + jnp.exp(q_log_std[ob]) * eps.reshape(-1, LATENT)
    mu, s = member_output(params, xb, z)
    return (DATA / BATCH) * jnp.sum(gaussian_nll(yb, mu, s)) / SAMPLES


def kl_to_standard_normal(q_mean, q_log_std):
    return jnp.sum(0.5 * (jnp.exp(2.0 * q_log_std) + q_mean**2 - 1.0) - q_log_std)


def adam(grads, state, step, lr, b1=0.9, b2=0.999, eps=1e-8):
    m, v = state
    m = jax.tree.map(lambda m, g: b1 * m + (1 - b1) * g, m, grads)
    v = jax.tree.map(lambda v, g: b2 * v + (1 - b2) * g * g, v, grads)
    corr1 = 1 - b1**step
    corr2 = 1 - b2**step
    update = jax.tree.map(lambda m, v: lr * (m / corr1) / (jnp.sqrt(v / corr2) + eps), m, v)
    return update, (m, v)


def total_member_loss(theta, q, x, y, obj, idx, eps):
    losses = jax.vmap(member_loss, in_axes=(0, None, None, None, None, None, 0, 0))(
        theta, q[0], q[1], x, y, obj, idx, eps)
    return jnp.sum(losses)


@jax.jit
def train_step(carry, x, y, obj, orders):
    theta, q, theta_opt, q_opt, step, key = carry
    key, k_eps = jax.random.split(key)
    # Each member walks its own order of the data, BATCH points a step. (The order is drawn once:
    # ofm draws a new one each epoch, a cost left out here in JAX's favour.)
    offset = (step % (DATA // BATCH)) * BATCH
    idx = jax.lax.dynamic_slice_in_dim(orders, offset, BATCH, axis=1)
    eps = jax.random.normal(k_eps, (MEMBERS, BATCH * SAMPLES, LATENT))
    loss, (g_theta, g_q) = jax.value_and_grad(total_member_loss, argnums=(0, 1))(
        theta, q, x, y, obj, idx, eps)
    # theta_m's gradient is its own member's; q's is the members' mean plus the KL's.
    kl, g_kl = jax.value_and_grad(lambda q: kl_to_standard_normal(*q))(q)
    g_q = jax.tree.map(lambda g, k: g / MEMBERS + k, g_q, g_kl)
    step = step + 1
    d_theta, theta_opt = adam(g_theta, theta_opt, step, 1e-3)
    d_q, q_opt = adam(g_q, q_opt, step, 1e-2)
    theta = jax.tree.map(lambda p, d: p - d, theta, d_theta)
    q = jax.tree.map(lambda p, d: p - d, q, d_q)
    return (theta, q, theta_opt, q_opt, step, key), loss / MEMBERS + kl


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=11, help="timed batches (default 11)")
    parser.add_argument("--warmup", type=int, default=200, help="untimed steps (default 200)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    key = jax.random.PRNGKey(args.seed)
    k_data, k_theta, k_order, k_run = jax.random.split(key, 4)
    kx, ky = jax.random.split(k_data)
    # Values do not affect the timing; as `ofm bench train-step`'s synthetic throws.
    x = jax.random.uniform(kx, (DATA, OBSERVED), minval=-1.7, maxval=1.7)
    y = jax.random.uniform(ky, (DATA,), minval=-2.0, maxval=2.0)
    obj = jnp.arange(DATA) % OBJECTS
    orders = jax.vmap(lambda k: jax.random.permutation(k, DATA))(
        jax.random.split(k_order, MEMBERS))

    theta = jax.vmap(init_member)(jax.random.split(k_theta, MEMBERS))
    q = (jnp.zeros((OBJECTS, LATENT)), jnp.full((OBJECTS, LATENT), jnp.log(0.3)))
    zeros = lambda tree: jax.tree.map(jnp.zeros_like, tree)
    carry = (theta, q, (zeros(theta), zeros(theta)), (zeros(q), zeros(q)), 0, k_run)

    # As ofm's `median_time`: after the warm-up, 11 batches of calls filling >= 30 ms each, the
    # median of their per-step times. A batch waits only for its last step, so that JAX may
    # overlap a step's dispatch with the one before (the way most favourable to JAX).
    start = time.perf_counter()
    for _ in range(args.warmup):
        carry, loss = train_step(carry, x, y, obj, orders)
    jax.block_until_ready(carry)
    per_step = (time.perf_counter() - start) / args.warmup
    reps = max(1, math.ceil(0.03 / per_step))
    times = []
    for _ in range(args.batches):
        start = time.perf_counter()
        for _ in range(reps):
            carry, loss = train_step(carry, x, y, obj, orders)
        jax.block_until_ready(carry)
        times.append((time.perf_counter() - start) / reps)
    print(json.dumps({
        "ms_per_step": statistics.median(times) * 1e3,
        "ms_per_step_fastest_batch": min(times) * 1e3,
        "steps_per_batch": reps,
        "loss": float(loss),
        "jax": jax.__version__,
        "cpus": os.cpu_count(),
    }))


if __name__ == "__main__":
    main()
