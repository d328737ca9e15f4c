r"""Proximal policy optimization (PPO, clipped surrogate) on the JAX env, PureJaxRL style, on optax.

Everything runs under one ``jit`` per chunk of updates: ``num_envs`` envs stepped as one
``vmap`` (:meth:`~ripjax.env.core.FurutaEnv.step_autoreset`), a rollout of ``num_steps``
samples as a ``lax.scan``, generalized advantage estimation (GAE) as a reverse
``lax.scan``, then ``epochs`` passes over ``minibatches`` shuffled minibatches of Adam
steps, all inside a ``lax.scan`` over the chunk's updates. The host sees the training only
between chunks (``progress_fn(update, metrics)``), so there is no host round trip per step.

**Policy** (actor): a Gaussian in the pre-squash space, ``a ~ N(m(o), sigma^2)``, with ``m``
the MLP of :func:`ripjax.env.policy.mlp_apply` before its ``tanh`` (input scaled by
:func:`~ripjax.env.policy.obs_scale`, tanh hidden layers, linear output) and a learned,
state-independent ``log sigma``; the env gets ``V = v_scale tanh(a)`` [V]. The squash's
Jacobian cancels in PPO's probability ratio, so the ratio is that of the Gaussian. The
deterministic policy (the mean, ``V = v_scale tanh(m(o))``) is exactly
:func:`~ripjax.env.policy.mlp_apply` of the returned :class:`~ripjax.env.policy.MlpParams`:
it is what :func:`~ripjax.env.policy.save_policy` writes and the sweep scores.

**Critic**: a separate MLP of the observation *and* the true state, the plant's time left
and nothing else a rig would not give the actor (an asymmetric critic: the value is used in
training only). With GAE:

.. math:: \delta_k = r_k + \gamma (1 - d_k) V(s_{k+1}) - V(s_k), \qquad
          \hat A_k = \delta_k + \gamma\lambda (1 - d_k) \hat A_{k+1}

(``d_k``: the episode ended at step ``k``, terminated or truncated; the time left in the
critic's input makes a truncation a terminal state of the time-augmented problem). Loss per
minibatch (advantages normalized within it):

.. math:: L = -\mathbb E[\min(\rho \hat A, \mathrm{clip}(\rho, 1-\epsilon, 1+\epsilon) \hat A)]
          + c_v \mathbb E[(V - \hat R)^2] - c_e H, \qquad \rho = \pi(a|o) / \pi_{old}(a|o).

**Domain randomization**: ``bank`` is a batch of :class:`~ripjax.env.core.EnvParams` (leading
axis ``B``); every episode (at the start and at each auto-reset) draws its plant from the
bank uniformly. **Reproducible**: everything random comes from ``seed``; the same seed gives
the same parameters bit for bit (the same compiled program on the same machine).
``termination_penalty`` is subtracted from the reward of a step that terminates (arm limit,
divergence, the balance task's fall) so that ending an episode early never pays.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .core import EnvParams, FurutaEnv, obs_size
from .policy import MlpParams, obs_scale

__all__ = ["PPOConfig", "PPOResult", "train_ppo", "actor_mean", "critic_input_size", "evaluate_policy"]


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO's settings (hashable). num_envs, num_steps: envs and samples per rollout (a
    batch of ``num_envs * num_steps``); num_updates: rollouts + optimizations; epochs,
    minibatches: passes over the batch and minibatches per pass; gamma, gae_lambda: the
    discount and GAE's lambda (per env step); clip_eps: the ratio's clip; vf_coef,
    ent_coef: the value and entropy weights; lr: Adam's step (annealed linearly to 0 with
    ``anneal_lr``); max_grad_norm: the global gradient-norm clip; hidden, critic_hidden:
    tanh layer sizes; log_std_init: the initial ``log sigma`` (pre-squash); out_scale: the
    actor's initial output-layer scale; termination_penalty: subtracted on termination;
    reward_scale: the factor on the reward the critic and the advantages see (keeps the value
    loss from dominating the shared gradient-norm clip);
    chunk: updates per jitted call (progress is reported between chunks); seed."""

    num_envs: int = 512
    num_steps: int = 64
    num_updates: int = 300
    epochs: int = 4
    minibatches: int = 8
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    lr: float = 3e-4
    anneal_lr: bool = True
    max_grad_norm: float = 0.5
    hidden: tuple = (64, 64)
    critic_hidden: tuple = (128, 128)
    log_std_init: float = -0.5
    out_scale: float = 0.5
    termination_penalty: float = 10.0
    reward_scale: float = 0.1
    chunk: int = 10
    seed: int = 0

    def __post_init__(self):
        for f in ("num_envs", "num_steps", "num_updates", "epochs", "minibatches", "chunk"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"PPOConfig.{f} must be an integer >= 1, got {v!r}")
        if (self.num_envs * self.num_steps) % self.minibatches:
            raise ValueError(f"PPOConfig: num_envs * num_steps ({self.num_envs * self.num_steps}) must be a multiple "
                             f"of minibatches ({self.minibatches})")  # fmt: skip
        for f in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, f) <= 1:
                raise ValueError(f"PPOConfig.{f} must be in [0, 1], got {getattr(self, f)!r}")
        for f in ("clip_eps", "lr", "max_grad_norm", "out_scale", "reward_scale"):
            if not getattr(self, f) > 0:
                raise ValueError(f"PPOConfig.{f} must be > 0, got {getattr(self, f)!r}")
        for f in ("vf_coef", "ent_coef", "termination_penalty"):
            if not (np.isfinite(getattr(self, f)) and getattr(self, f) >= 0):
                raise ValueError(f"PPOConfig.{f} must be a finite number >= 0, got {getattr(self, f)!r}")

    @property
    def steps_per_update(self) -> int:
        return self.num_envs * self.num_steps


class PPOResult(NamedTuple):
    params: MlpParams  # the deterministic policy (mlp_apply), float32
    log_std: float  # the final exploration std (pre-squash, log)
    history: dict  # per update: return and success of the episodes that ended, losses; per chunk: eval
    wall_s: float  # training wall time, compilation included [s]
    compile_s: float  # of which compiling the first chunk [s]
    env_steps: int  # env steps simulated in training
    initial_params: MlpParams  # the deterministic policy before training (the same seed's initialization)


def _glorot(key, sizes, last_scale, dtype):
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        key, k = jax.random.split(key)
        std = math.sqrt(2.0 / (a + b)) * (last_scale if i == len(sizes) - 2 else 1.0)
        layers.append((std * jax.random.normal(k, (a, b), dtype), jnp.zeros((b,), dtype)))
    return layers


def _mlp(layers, h):
    for W, b in layers[:-1]:
        h = jnp.tanh(h @ W + b)
    W, b = layers[-1]
    return (h @ W + b)[..., 0]


def actor_mean(layers, obs, obs_kind: str):
    """The policy's pre-squash mean ``m(o)`` (:func:`~ripjax.env.policy.mlp_apply` is ``v_scale tanh(m(o))``).

    Args:
      layers: the MLP's ``[(W, b), ...]``.
      obs: observations ``(..., obs_size)``.
      obs_kind: the env's observation kind (its input scale).

    Returns:
      ``m(o)``, shape ``(...)``.
    """
    return _mlp(layers, obs * jnp.asarray(obs_scale(obs_kind), obs.dtype))


def critic_input_size(obs_kind: str) -> int:
    """The critic's input: the scaled observation, the true state's ``(theta, cos alpha,
    sin alpha, theta_dot/10, alpha_dot/10)`` and the fraction of the episode left.

    Args:
      obs_kind: the env's observation kind.

    Returns:
      the input size.
    """
    return obs_size(obs_kind) + 6


def _critic_features(obs, st, env: FurutaEnv):
    c = env.config
    o = obs * jnp.asarray(obs_scale(c.obs), obs.dtype)
    left = 1.0 - st.step.astype(obs.dtype) / c.max_steps
    x = jnp.stack([st.theta, jnp.cos(st.alpha), jnp.sin(st.alpha), 0.1 * st.theta_dot, 0.1 * st.alpha_dot, left], axis=-1)
    return jnp.concatenate([o, x.astype(obs.dtype)], axis=-1)


class _Train(NamedTuple):  # what the scan over updates carries
    actor: list
    log_std: Any
    critic: list
    opt_state: Any
    env_state: Any
    obs: Any
    plant: Any  # the envs' current EnvParams
    ep_ret: Any
    key: Any


def _pick(bank, idx):
    return jax.tree_util.tree_map(lambda b: b[idx], bank)


def evaluate_policy(env: FurutaEnv, actor, v_scale, bank: EnvParams, key, n: int):
    """Deterministic episodes of the policy's mean on the first ``n`` plants of ``bank``.

    Args:
      env: the env (its task, horizon, observation).
      actor: the actor's layers.
      v_scale: the output scale [V].
      bank: a batch of env params (leading axis at least ``n``).
      key: the episodes' start states and encoder noise.
      n: episodes.

    Returns:
      ``(mean return, success rate, total variation of the voltage per episode [V])``.
    """
    kind = env.config.obs

    def one(i):
        prm = _pick(bank, i)
        k0, k1 = jax.random.split(jax.random.fold_in(key, i))
        obs, st = env.reset(k0, prm)

        def body(carry, t):
            obs, st, ret, alive, succ, tv, u_last = carry
            u = v_scale * jnp.tanh(actor_mean(actor, obs, kind))
            obs, st, r, term, trunc, info = env.step(jax.random.fold_in(k1, t), st, u, prm)
            ret = ret + jnp.where(alive, r, 0.0)
            succ = jnp.where(alive, info["success"], succ)
            tv = tv + jnp.where(alive & (t > 0), jnp.abs(info["u"] - u_last), 0.0)
            alive = alive & ~(term | trunc)
            return (obs, st, ret, alive, succ, tv, info["u"]), None

        z = jnp.zeros((), obs.dtype)
        init = (obs, st, z, jnp.ones((), bool), jnp.zeros((), bool), z, z)
        (_, _, ret, _, succ, tv, _), _ = jax.lax.scan(body, init, jnp.arange(env.config.max_steps))
        return ret, succ, tv

    ret, succ, tv = jax.vmap(one)(jnp.arange(n))
    return jnp.mean(ret), jnp.mean(succ.astype(ret.dtype)), jnp.mean(tv)


def train_ppo(env: FurutaEnv, bank: EnvParams, config: PPOConfig = PPOConfig(), *, v_scale: float | None = None,
              eval_bank: EnvParams | None = None, eval_episodes: int = 64,
              progress_fn: Callable[[int, dict], None] | None = None) -> PPOResult:  # fmt: skip
    """Train a policy with PPO (module docstring).

    Args:
      env: the env (task, observation, reward, horizon).
      bank: the training plants, :class:`~ripjax.env.core.EnvParams` with a leading axis ``B``
        (one plant: ``B = 1``); every episode draws one.
      config: PPO's settings (:class:`PPOConfig`).
      v_scale: the policy's output scale [V] (default: the bank's first plant's ``V_max``).
      eval_bank: plants of a deterministic evaluation after every chunk (default: none).
      eval_episodes: episodes of that evaluation (at most the eval bank's size).
      progress_fn: called as ``progress_fn(update, metrics)`` after every chunk.

    Returns:
      a :class:`PPOResult`.
    """
    import optax

    c, cfg = env.config, config
    B = int(np.shape(bank.plant.g)[0])
    dtype = jnp.asarray(bank.plant.g).dtype
    vs = float(np.asarray(bank.plant.V_max)[0]) if v_scale is None else float(v_scale)
    key = jax.random.key(cfg.seed)
    k_a, k_c, k_env, key = jax.random.split(key, 4)
    actor0 = _glorot(k_a, (obs_size(c.obs), *cfg.hidden, 1), cfg.out_scale, dtype)
    critic0 = _glorot(k_c, (critic_input_size(c.obs), *cfg.critic_hidden, 1), 1.0, dtype)
    log_std0 = jnp.asarray(cfg.log_std_init, dtype)
    n_mb = cfg.steps_per_update // cfg.minibatches
    total_steps = cfg.num_updates * cfg.epochs * cfg.minibatches
    lr = optax.linear_schedule(cfg.lr, 0.0, total_steps) if cfg.anneal_lr else cfg.lr
    opt = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr, eps=1e-5))
    opt_state0 = opt.init((actor0, log_std0, critic0))

    # the envs' first episodes
    ks = jax.random.split(k_env, cfg.num_envs)
    idx0 = jax.vmap(lambda k: jax.random.randint(jax.random.fold_in(k, 1), (), 0, B))(ks)
    plant0 = _pick(bank, idx0)
    obs0, st0 = jax.vmap(env.reset)(ks, plant0)
    half_log_2pie = 0.5 * math.log(2 * math.pi * math.e)

    def env_step(carry, k):
        actor, log_std, critic, obs, st, plant, ep_ret = carry
        k_a, k_s = jax.random.split(k)
        m = actor_mean(actor, obs, c.obs)
        v = _mlp(critic, _critic_features(obs, st, env))
        std = jnp.exp(log_std)
        a = m + std * jax.random.normal(k_a, m.shape, dtype)
        logp = -0.5 * ((a - m) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        keys = jax.random.split(k_s, cfg.num_envs)
        idx = jax.vmap(lambda kk: jax.random.randint(jax.random.fold_in(kk, 1), (), 0, B))(keys)
        new_plant = _pick(bank, idx)
        obs2, st2, r, term, trunc, info = jax.vmap(env.step_autoreset)(keys, st, vs * jnp.tanh(a), plant, new_plant)
        done = term | trunc
        r = r - cfg.termination_penalty * term.astype(dtype)
        ep_ret2 = ep_ret + r
        r = cfg.reward_scale * r  # what the critic learns (the returns reported are unscaled)
        plant2 = jax.tree_util.tree_map(lambda n_, o_: jnp.where(jnp.reshape(done, done.shape + (1,) * (n_.ndim - 1)), n_, o_),
                                        new_plant, plant)  # fmt: skip
        out = {"obs": obs, "crit": _critic_features(obs, st, env), "a": a, "logp": logp, "v": v, "r": r,
               "done": done.astype(dtype), "ep_ret": jnp.where(done, ep_ret2, 0.0),
               "ep_succ": (done & info["success"]).astype(dtype), "ep_n": done.astype(dtype)}  # fmt: skip
        return (actor, log_std, critic, obs2, st2, plant2, jnp.where(done, 0.0, ep_ret2)), out

    def loss_fn(p, mb):
        actor, log_std, critic = p
        m = actor_mean(actor, mb["obs"], c.obs)
        std = jnp.exp(log_std)
        logp = -0.5 * ((mb["a"] - m) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        ratio = jnp.exp(logp - mb["logp"])
        adv = (mb["adv"] - jnp.mean(mb["adv"])) / (jnp.std(mb["adv"]) + 1e-8)
        pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv))
        v = _mlp(critic, mb["crit"])
        vl = jnp.mean((v - mb["ret"]) ** 2)
        ent = log_std + half_log_2pie
        return pg + cfg.vf_coef * vl - cfg.ent_coef * ent, (pg, vl, ent)

    def update(tr: _Train, k):
        k_roll, k_perm = jax.random.split(k)
        carry = (tr.actor, tr.log_std, tr.critic, tr.obs, tr.env_state, tr.plant, tr.ep_ret)
        carry, traj = jax.lax.scan(env_step, carry, jax.random.split(k_roll, cfg.num_steps))
        _, _, _, obs, st, plant, ep_ret = carry
        v_last = _mlp(tr.critic, _critic_features(obs, st, env))

        def gae(a_next_v_next, x):
            a_next, v_next = a_next_v_next
            nd = 1.0 - x["done"]
            delta = x["r"] + cfg.gamma * v_next * nd - x["v"]
            a_ = delta + cfg.gamma * cfg.gae_lambda * nd * a_next
            return (a_, x["v"]), a_

        _, adv = jax.lax.scan(gae, (jnp.zeros_like(v_last), v_last), traj, reverse=True)
        batch = {"obs": traj["obs"], "crit": traj["crit"], "a": traj["a"], "logp": traj["logp"], "adv": adv,
                 "ret": adv + traj["v"]}  # fmt: skip
        batch = jax.tree_util.tree_map(lambda x: x.reshape((cfg.steps_per_update,) + x.shape[2:]), batch)

        def epoch(state, ke):
            p, o = state
            perm = jax.random.permutation(ke, cfg.steps_per_update)
            mbs = jax.tree_util.tree_map(lambda x: x[perm].reshape((cfg.minibatches, n_mb) + x.shape[1:]), batch)

            def mb_step(state, mb):
                p, o = state
                (_, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(p, mb)
                upd, o = opt.update(g, o, p)
                return (optax.apply_updates(p, upd), o), aux

            (p, o), aux = jax.lax.scan(mb_step, (p, o), mbs)
            return (p, o), aux

        p0 = (tr.actor, tr.log_std, tr.critic)
        (p, o), aux = jax.lax.scan(epoch, (p0, tr.opt_state), jax.random.split(k_perm, cfg.epochs))
        n_ep = jnp.sum(traj["ep_n"])
        metrics = {"episodes": n_ep, "return": jnp.sum(traj["ep_ret"]) / jnp.maximum(n_ep, 1.0),
                   "success": jnp.sum(traj["ep_succ"]) / jnp.maximum(n_ep, 1.0), "reward": jnp.mean(traj["r"]),
                   "pg_loss": jnp.mean(aux[0]), "v_loss": jnp.mean(aux[1]), "std": jnp.exp(p[1])}  # fmt: skip
        new = _Train(actor=p[0], log_std=p[1], critic=p[2], opt_state=o, env_state=st, obs=obs, plant=plant,
                     ep_ret=ep_ret, key=tr.key)  # fmt: skip
        return new, metrics

    @jax.jit
    def run_chunk(tr, keys):
        return jax.lax.scan(update, tr, keys)

    eval_fn = None
    if eval_bank is not None:
        n_eval = min(int(eval_episodes), int(np.shape(eval_bank.plant.g)[0]))
        eval_fn = jax.jit(lambda actor, k: evaluate_policy(env, actor, vs, eval_bank, k, n_eval))

    t0 = time.perf_counter()
    tr = _Train(actor=actor0, log_std=log_std0, critic=critic0, opt_state=opt_state0, env_state=st0, obs=obs0,
                plant=plant0, ep_ret=jnp.zeros((cfg.num_envs,), dtype), key=key)  # fmt: skip
    keys = jax.random.split(key, cfg.num_updates + 1)
    k_eval, keys = keys[0], keys[1:]
    first = min(cfg.chunk, cfg.num_updates)
    compiled = {first: run_chunk.lower(tr, keys[:first]).compile()}
    compile_s = time.perf_counter() - t0
    hist: dict[str, list] = {}
    done_u = 0
    while done_u < cfg.num_updates:
        n = min(cfg.chunk, cfg.num_updates - done_u)
        if n not in compiled:
            compiled[n] = run_chunk.lower(tr, keys[done_u : done_u + n]).compile()
        tr, m = compiled[n](tr, keys[done_u : done_u + n])
        for k_, v in m.items():
            hist.setdefault(k_, []).extend(np.asarray(v).tolist())
        done_u += n
        last = {k_: v[-1] for k_, v in hist.items()}
        if eval_fn is not None:
            er, es, etv = (float(x) for x in eval_fn(tr.actor, k_eval))
            hist.setdefault("eval_update", []).append(done_u)
            hist.setdefault("eval_return", []).append(er)
            hist.setdefault("eval_success", []).append(es)
            hist.setdefault("eval_tv", []).append(etv)
            last |= {"eval_return": er, "eval_success": es, "eval_tv": etv}
        if progress_fn is not None:
            progress_fn(done_u, last | {"elapsed_s": time.perf_counter() - t0, "env_steps": done_u * cfg.steps_per_update})
    wall = time.perf_counter() - t0
    f32 = lambda layers: MlpParams([(W.astype(jnp.float32), b.astype(jnp.float32)) for W, b in layers],  # noqa: E731
                                   jnp.asarray(vs, jnp.float32))
    return PPOResult(params=f32(tr.actor), log_std=float(tr.log_std), history=hist, wall_s=wall, compile_s=compile_s,
                     env_steps=cfg.num_updates * cfg.steps_per_update, initial_params=f32(actor0))  # fmt: skip
