"""Goal-conditioned DDPG: the actor-critic of one HAC level, its losses and its update.

Parameters of a level carry a leading *module* axis (1 for a plain level, one per detector module
for CoHAC's moduled level) and critics a second leading axis of 1 or 2 (clipped double Q).

The numeric hyper-parameters (learning rates, gamma, tau) are not part of the static `LevelNets`: they are
a `DdpgHyper` of traced scalars, so a batch of runs can train with different values in one program.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from cohac_jax.networks import Actor, Critic


@struct.dataclass
class Transition:
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    goal: jax.Array
    terminal: jax.Array


@struct.dataclass
class DdpgHyper:
    """One run's numeric DDPG hyper-parameters (float32 scalars; batched over runs like the rest of the state)."""

    actor_lr: jax.Array
    critic_lr: jax.Array
    gamma: jax.Array
    tau: jax.Array

    @classmethod
    def of(cls, actor_lr: float, critic_lr: float, gamma: float, tau: float) -> DdpgHyper:
        f = lambda x: jnp.asarray(x, jnp.float32)
        return cls(f(actor_lr), f(critic_lr), f(gamma), f(tau))


# Adam's direction without its step size: the step size is multiplied in from the traced hyper-parameters
# (optax.adam(lr) is exactly chain(scale_by_adam(), scale(-lr)))
ADAM = optax.scale_by_adam()


@struct.dataclass
class ActorCritic:
    """One module's actor-critic: params and optimiser states (targets are None when off)."""

    actor: dict
    critic: dict  # leading axis n_critics
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    target_actor: dict | None = None
    target_critic: dict | None = None


@struct.dataclass
class FlatActorCritic:
    """`ActorCritic` with every params tree (and its Adam moments) raveled to one vector (`LevelNets.flatten`)."""

    actor: jax.Array
    critic: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    target_actor: jax.Array | None = None
    target_critic: jax.Array | None = None


@dataclass(frozen=True)
class LevelNets:
    """Static description of one level's networks and its DDPG update."""

    obs_dim: int
    goal_dim: int
    action_dim: int
    half_range: tuple[float, ...]
    offset: tuple[float, ...]
    hidden: tuple[int, ...]
    q_bound: float | None  # H for HAC levels: Q and targets live in [-H, 0]
    n_critics: int = 1
    target_networks: bool = False
    lr_decay_updates: int = 0  # 0: constant learning rates
    lr_final: float = 0.1
    layer_norm: str = "off"  # "off" | "critic" | "both" (HacConfig.layer_norm)

    @property
    def actor(self) -> Actor:
        return Actor(self.hidden, self.action_dim, self.layer_norm == "both")

    @property
    def critic(self) -> Critic:
        return Critic(self.hidden, self.q_bound, self.layer_norm != "off")

    # --- forward passes ---------------------------------------------------------------------
    def act(self, actor_params: dict, obs: jax.Array, goal: jax.Array) -> jax.Array:
        hr, off = jnp.asarray(self.half_range, jnp.float32), jnp.asarray(self.offset, jnp.float32)
        return self.actor.apply(actor_params, obs, goal, hr, off)

    def q(self, critic_params: dict, obs: jax.Array, action: jax.Array, goal: jax.Array) -> jax.Array:
        """Q of every critic: shape (n_critics, ...)."""
        return jax.vmap(lambda p: self.critic.apply(p, obs, action, goal))(critic_params)

    # --- init -------------------------------------------------------------------------------
    def init(self, key: jax.Array) -> ActorCritic:
        ka, kc = jax.random.split(key)
        o, g, a = jnp.zeros(self.obs_dim), jnp.zeros(self.goal_dim), jnp.zeros(self.action_dim)
        hr, off = jnp.ones(self.action_dim), jnp.zeros(self.action_dim)
        actor = self.actor.init(ka, o, g, hr, off)
        critic = jax.vmap(lambda k: self.critic.init(k, o, a, g))(jax.random.split(kc, self.n_critics))
        targets = (actor, critic) if self.target_networks else (None, None)
        return ActorCritic(actor, critic, ADAM.init(actor), ADAM.init(critic), *targets)

    # --- losses -----------------------------------------------------------------------------
    def td_target(self, ac: ActorCritic, batch: Transition, gamma: jax.Array) -> jax.Array:
        actor = ac.target_actor if self.target_networks else ac.actor
        critic = ac.target_critic if self.target_networks else ac.critic
        next_a = self.act(actor, batch.next_obs, batch.goal)
        next_q = jnp.min(self.q(critic, batch.next_obs, next_a, batch.goal), axis=0)
        y = batch.reward + gamma * (1.0 - batch.terminal) * next_q
        if self.q_bound is not None:
            y = jnp.clip(y, -self.q_bound, 0.0)
        return jax.lax.stop_gradient(y)

    def critic_loss(self, critic: dict, batch: Transition, y: jax.Array) -> jax.Array:
        q = self.q(critic, batch.obs, batch.action, batch.goal)
        return jnp.mean(jnp.sum((q - y[None]) ** 2, axis=0))

    def actor_loss(self, actor: dict, critic: dict, batch: Transition) -> jax.Array:
        a = self.act(actor, batch.obs, batch.goal)
        return -jnp.mean(self.q(critic, batch.obs, a, batch.goal)[0])

    # --- one minibatch update: critic, then actor (as in HAC) --------------------------------
    def update(self, ac: ActorCritic, batch: Transition, hp: DdpgHyper) -> tuple[ActorCritic, dict]:
        """One update on the params trees, per-leaf Adam: what `hac.learning.learn` runs for two critics and target
        networks (`flat_updates`); `update_flat` is the same step on raveled vectors."""
        same = lambda t: t
        return self._update(ac, batch, hp, same, same, same)

    @property
    def flat_updates(self) -> bool:
        """Whether `hac.learning.learn` carries the raveled form. Not with two critics nor target networks: there the
        raveled form rounds the output biases' gradient sums and the soft updates differently in a few last bits
        (`tests/test_learn_identical.py`), and results must not change."""
        return not self.target_networks and self.n_critics == 1

    def update_flat(self, ac: FlatActorCritic, batch: Transition, hp: DdpgHyper) -> tuple[FlatActorCritic, dict]:
        """`update` on raveled vectors (`flatten`; one critic, no target networks): Adam is elementwise, so one op
        per vector instead of one per leaf gives the same numbers with fewer ops (docs/performance.md)."""
        if not self.flat_updates:
            raise ValueError("update_flat: two critics and target networks update with `update` (flat_updates)")
        ua, uc = self._unravel
        return self._update(ac, batch, hp, ua, uc, lambda g: ravel_pytree(g)[0])

    def _update(self, ac, batch: Transition, hp: DdpgHyper, actor_view, critic_view, ravel):
        """The DDPG step on params held in either form: `*_view` turns a held actor / critic into its params tree
        (the identity for trees), `ravel` a gradient tree into the held form. Adam and the step act on the held
        form (one op per vector when raveled); the losses and gradients on the trees."""
        step = lambda p, d, lr: jax.tree_util.tree_map(lambda x, u: x - lr * u, p, d)
        if self.lr_decay_updates:  # by this module's own update count (Adam's), so each module anneals on its own
            frac = 1.0 - ac.critic_opt.count.astype(jnp.float32) / self.lr_decay_updates
            scale = jnp.maximum(frac, self.lr_final)
            hp = hp.replace(actor_lr=hp.actor_lr * scale, critic_lr=hp.critic_lr * scale)
        tree = ac.replace(actor=actor_view(ac.actor), critic=critic_view(ac.critic))
        y = self.td_target(tree, batch, hp.gamma)
        c_loss, c_grad = jax.value_and_grad(self.critic_loss)(tree.critic, batch, y)
        c_dir, critic_opt = ADAM.update(ravel(c_grad), ac.critic_opt, ac.critic)
        critic = step(ac.critic, c_dir, hp.critic_lr)
        a_loss, a_grad = jax.value_and_grad(self.actor_loss)(tree.actor, critic_view(critic), batch)
        a_dir, actor_opt = ADAM.update(ravel(a_grad), ac.actor_opt, ac.actor)
        actor = step(ac.actor, a_dir, hp.actor_lr)
        new = ac.replace(actor=actor, critic=critic, actor_opt=actor_opt, critic_opt=critic_opt)
        if self.target_networks:
            new = new.replace(
                target_actor=optax.incremental_update(actor, ac.target_actor, hp.tau),
                target_critic=optax.incremental_update(critic, ac.target_critic, hp.tau),
            )
        return new, {"critic_loss": c_loss, "actor_loss": a_loss, "q_mean": jnp.mean(y)}

    # --- the raveled form of one module's ActorCritic -----------------------------------------
    @cached_property
    def _unravel(self):
        """(actor, critic) vector -> params tree (static: from the init's shapes)."""
        shapes = jax.eval_shape(self.init, jax.random.PRNGKey(0))
        zeros = lambda t: jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), t)
        return ravel_pytree(zeros(shapes.actor))[1], ravel_pytree(zeros(shapes.critic))[1]

    def flatten(self, ac: ActorCritic) -> FlatActorCritic:
        flat = lambda t: None if t is None else ravel_pytree(t)[0]
        opt = lambda o: o._replace(mu=flat(o.mu), nu=flat(o.nu))
        return FlatActorCritic(
            flat(ac.actor),
            flat(ac.critic),
            opt(ac.actor_opt),
            opt(ac.critic_opt),
            flat(ac.target_actor),
            flat(ac.target_critic),
        )

    def unflatten(self, ac: FlatActorCritic) -> ActorCritic:
        ua, uc = self._unravel
        tree = lambda u, v: None if v is None else u(v)
        opt = lambda o, u: o._replace(mu=u(o.mu), nu=u(o.nu))
        return ActorCritic(
            ua(ac.actor),
            uc(ac.critic),
            opt(ac.actor_opt, ua),
            opt(ac.critic_opt, uc),
            tree(ua, ac.target_actor),
            tree(uc, ac.target_critic),
        )
