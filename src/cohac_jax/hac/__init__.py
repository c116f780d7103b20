"""HAC, the hierarchy of actor-critic levels each proposing subgoals to the one below, as compiled JAX programs.

The stages: `structure` (the levels, their networks and state), `acting` (one episode's rollout), `hindsight` (the
relabelled transitions stored in each level's replay ring), `learning` (the levels' minibatch updates), `episode`
(an episode end to end, training and test, and a plain HAC training loop); `ddpg` holds the update of one level.
"""

from cohac_jax.hac.episode import test_episode, train, train_episode
from cohac_jax.hac.structure import Hac, TrainState, build, init_train_state

__all__ = ["build", "Hac", "init_train_state", "test_episode", "train", "train_episode", "TrainState"]
