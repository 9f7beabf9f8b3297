"""ε-greedy action selection: the probabilities (a pure function) and the actor (a TensorDict module).

With ``A`` actions, action values ``Q(s, ·)`` and ``G(s) = argmax_a Q(s, a)`` the set of greedy actions
(all actions tied at the maximum), the ε-greedy policy is

    ``π(a|s) = ε / A + (1 − ε) · 1[a ∈ G(s)] / |G(s)|``

"with probability 1 − ε choose the greedy action, with probability ε choose an action at random" (lecture
note 000, "ε-Greedy Exploration"; Sutton & Barto, 2nd ed., §2.2 and §5.4). The random action is drawn from
*all* ``A`` actions, so a greedy action gets ``ε/A + (1 − ε)/|G(s)|``. Ties between greedy actions are
broken uniformly at random: they share the greedy mass. Breaking them by the lowest index instead would
bias an agent whose table starts at 0 towards action 0 (Sutton & Barto break ties randomly throughout).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey
from torchrl.data import Categorical
from torchrl.envs.utils import ExplorationType, exploration_type

from components.checks import check_count
from components.functional.sampling import sample_categorical
from components.functional.policies import align_with_leading_dims, epsilon_greedy_probabilities_unchecked
from components.modules.schedules import ConstantSchedule, EpsilonSchedule

__all__ = ["EpsilonGreedyActor"]


class EpsilonGreedyActor(TensorDictModuleBase):
    """ε-greedy actor over action values, with a per-run ε schedule and the behaviour log-probability.

    Reads ``action_value`` ``[*batch_shape, *extra, A]`` (e.g. written by :class:`QTable`) and writes

    * ``action``: int64 index ``[*batch_shape, *extra]``, drawn from ``π(·|s)`` of
      :func:`~components.functional.epsilon_greedy_probabilities` -- one inverse-CDF draw per batch element
      (:func:`~components.functional.sampling.sample_categorical`), so ties between greedy actions are
      broken uniformly at random;
    * ``action_log_prob``: ``log π(action|s)`` ``[*batch_shape, *extra]``, the log-probability of the action
      under the policy that took it (the behaviour policy μ). Stored with every transition, it makes
      importance ratios ``π(a|s)/μ(a|s)`` computable later, after μ's ε has moved on (lecture note 000,
      "Importance Sampling for Off-Policy TD"; Sutton & Barto, 2nd ed., §5.5, §7.3);
    * ``action_probs`` (only when ``probs_key`` is set): the whole distribution ``[*batch_shape, *extra, A]``.

    Run ``i`` uses its own ``ε_i`` from ``schedule.value()``, broadcast over the extra dimensions. A
    per-state schedule (:class:`~components.modules.schedules.StateVisitSchedule`, ``ε(s) = N0/(N0 + N(s))``)
    is asked for the ε of each state instead, read from ``observation_key``. Outputs carry no gradient:
    acting is not differentiated.

    **Exploration type.** Like TorchRL's exploration modules it follows
    :func:`torchrl.envs.utils.exploration_type`: under ``ExplorationType.RANDOM`` or when none is set (the
    default of ``env.rollout``; collectors set ``RANDOM``) it samples as above. Under any other type --
    ``DETERMINISTIC`` (e.g. ``with set_exploration_type(ExplorationType.DETERMINISTIC):`` for evaluation),
    ``MODE``, ``MEAN``, ``MEDIAN`` -- it acts greedily with ties going to the lowest index, so evaluation is
    reproducible, and writes ``action_log_prob = 0`` (and a one-hot ``action_probs``): the log-probability
    of the deterministic greedy policy that actually chose the action. This keeps the one rule "the
    log-probability stored is that of the policy that took the action" in both modes; an evaluation
    trajectory is therefore never mistaken for ε-greedy data.

    **Why not** :class:`torchrl.modules.EGreedyModule`\\ ? TorchRL's module runs after a greedy
    ``QValueModule`` and, with probability ε, overwrites the action by a ``spec.rand()`` sample. It has one
    scalar ε for the whole batch, annealed linearly by ``step()`` (in a Python loop over frames); it
    draws from the global RNG; it keeps ``argmax``'s lowest-index tie-breaking; and it writes no
    log-probability of the behaviour policy. A course needs per-run schedules (including GLIE's ε = 1/k,
    counted in episodes per run), random tie-breaking, a seeded generator of its own, and ``log μ(a|s)``
    for off-policy corrections, hence this actor. It reuses TorchRL where it can: it is a
    ``TensorDictModuleBase`` (so ``TensorDictSequential(QTable(...), EpsilonGreedyActor(...))`` is a policy
    for ``env.rollout`` and collectors), accepts a TorchRL ``Categorical`` spec for the action space, honours
    TorchRL's exploration type, and mirrors ``EGreedyModule.step(frames)``.

    Args:
        n_actions: number of actions ``A``, or a TorchRL :class:`~torchrl.data.Categorical` spec
            (e.g. ``env.action_spec``) whose ``n`` is used.
        schedule: an :class:`~components.modules.schedules.EpsilonSchedule`, or a number in [0, 1] for a
            :class:`~components.modules.schedules.ConstantSchedule`. Its ``batch_shape`` must broadcast to
            the actor's (a schedule with ``batch_shape=()`` is one ε shared by all runs).
        batch_shape: independent runs, e.g. ``[n_runs]``; ``action_value`` must start with these dims.
        action_value_key: key read.
        action_key: key of the action written.
        log_prob_key: key of ``log π(action|s)`` written; ``None`` to not write it.
        probs_key: key of the whole distribution; ``None`` (default) to not write it.
        generator: a ``torch.Generator`` used for every draw (the same seed gives the same actions);
            ``None`` uses torch's global generator. Its state is saved in ``state_dict()``.
        observation_key: the integer state, read only when the schedule's ε depends on the state.

    Example:
        >>> env = make_env("cliff-walking", batch_size=[10])
        >>> policy = TensorDictSequential(
        ...     QTable(env.n_states, env.n_actions, [10]),
        ...     EpsilonGreedyActor(env.n_actions, GlieSchedule(batch_shape=[10]), [10]),
        ... )
        >>> trajectory = env.rollout(100, policy)          # [10, T]: action, action_log_prob, ...
        >>> policy[1].step(1)                              # per env step, or...
        >>> policy[1].episode_done(trajectory["next", "done"][:, -1])   # ...per finished episode
    """

    def __init__(
        self,
        n_actions: int | Categorical,
        schedule: EpsilonSchedule | float = 0.1,
        batch_shape: Sequence[int] | torch.Size = (),
        *,
        action_value_key: NestedKey = "action_value",
        action_key: NestedKey = "action",
        log_prob_key: NestedKey | None = "action_log_prob",
        probs_key: NestedKey | None = None,
        generator: torch.Generator | None = None,
        observation_key: NestedKey = "observation",
    ):
        super().__init__()
        self.n_actions = _n_actions_from(n_actions)
        self.batch_shape = torch.Size(batch_shape)
        if not isinstance(schedule, EpsilonSchedule):
            schedule = ConstantSchedule(schedule, self.batch_shape)
        try:
            broadcast = torch.broadcast_shapes(schedule.batch_shape, self.batch_shape)
        except RuntimeError:
            broadcast = None
        if broadcast != self.batch_shape:
            raise ValueError(
                f"the schedule's batch_shape {list(schedule.batch_shape)} must broadcast to the actor's "
                f"batch_shape {list(self.batch_shape)}; build it with batch_shape={list(self.batch_shape)}"
            )
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        self.schedule = schedule
        self.generator = generator
        self.action_value_key = action_value_key
        self.action_key = action_key
        self.log_prob_key = log_prob_key
        self.probs_key = probs_key
        self.observation_key = observation_key
        self.in_keys = [action_value_key] + ([observation_key] if schedule.per_state else [])
        self.out_keys = [key for key in (action_key, log_prob_key, probs_key) if key is not None]

    # -------------------------------------------------------------- the schedule, for the training loop
    @property
    def epsilon(self) -> torch.Tensor:
        """Current ε of every run, shape ``batch_shape``."""
        return self.schedule.value().expand(self.batch_shape)

    def step(self, n: int | torch.Tensor = 1) -> None:
        """Advance the schedule by ``n`` environment steps per run (as ``EGreedyModule.step(frames)``)."""
        self.schedule.step(n)

    def episode_done(self, mask: torch.Tensor) -> None:
        """Tell the schedule which runs finished an episode (bool ``[*batch_shape]`` or ``[*batch_shape, 1]``), or how many (integer counts)."""
        self.schedule.episode_done(mask)

    def count_visits(self, states: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Tell a per-state schedule which states were visited (ignored by the other schedules)."""
        self.schedule.count_visits(states, mask)

    # -------------------------------------------------------------- acting
    @dispatch(auto_batch_size=False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        q_values = self._checked_action_values(tensordict.get(self.action_value_key)).detach()
        if exploration_type() in (ExplorationType.RANDOM, None):
            if self.schedule.per_state:
                states = tensordict.get(self.observation_key)
                if states.shape != q_values.shape[:-1]:
                    raise ValueError(
                        f"{self.observation_key!r} must have the shape of {self.action_value_key!r} without its "
                        f"action dim, {list(q_values.shape[:-1])}, got {list(states.shape)}"
                    )
                epsilon = self.schedule.value_at(states)
            else:
                epsilon = self.epsilon
            # The schedule's ε lies in [0, 1] by its contract (checked when it was built), so the kernel is
            # called without the per-call checks of epsilon_greedy_probabilities.
            epsilon = epsilon.to(q_values.device, q_values.dtype)
            epsilon = align_with_leading_dims(epsilon, q_values.shape[:-1], "epsilon")
            probabilities = epsilon_greedy_probabilities_unchecked(q_values, epsilon.unsqueeze(-1))
            action = sample_categorical(probabilities, self.generator)
        else:
            action = q_values.argmax(-1)  # documented: the first maximal index
            probabilities = torch.nn.functional.one_hot(action, self.n_actions).to(q_values.dtype)
        tensordict.set(self.action_key, action)
        if self.log_prob_key is not None:
            chosen_probability = probabilities.gather(-1, action.unsqueeze(-1)).squeeze(-1)
            tensordict.set(self.log_prob_key, chosen_probability.log())
        if self.probs_key is not None:
            tensordict.set(self.probs_key, probabilities)
        return tensordict

    def _checked_action_values(self, q_values: torch.Tensor) -> torch.Tensor:
        key = self.action_value_key
        if q_values.ndim < len(self.batch_shape) + 1 or q_values.shape[-1] != self.n_actions:
            raise ValueError(
                f"{key!r} must have shape [*batch_shape, ..., n_actions] with n_actions={self.n_actions}, "
                f"got {list(q_values.shape)}"
            )
        if q_values.shape[: len(self.batch_shape)] != self.batch_shape:
            raise ValueError(
                f"{key!r} must start with the actor's batch_shape {list(self.batch_shape)} (one ε per run), "
                f"got shape {list(q_values.shape)}"
            )
        if not q_values.is_floating_point():
            raise ValueError(f"{key!r} must be a floating tensor, got dtype {q_values.dtype}")
        if q_values.isnan().any():
            raise ValueError(f"{key!r} contains NaN: cannot choose a greedy action")
        return q_values

    # -------------------------------------------------------------- checkpoints: the generator's state too
    def get_extra_state(self) -> dict:
        return {"generator_state": None if self.generator is None else self.generator.get_state()}

    def set_extra_state(self, state: dict) -> None:
        generator_state = state.get("generator_state") if state else None
        if generator_state is not None and self.generator is not None:
            self.generator.set_state(generator_state)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(n_actions={self.n_actions}, schedule={self.schedule!r}, "
            f"batch_shape={list(self.batch_shape)}, in_keys={self.in_keys}, out_keys={self.out_keys})"
        )


def _n_actions_from(n_actions) -> int:
    if isinstance(n_actions, Categorical):
        return int(n_actions.n)
    if hasattr(n_actions, "shape") and hasattr(n_actions, "rand"):  # some other TorchRL spec
        raise TypeError(
            f"the ε-greedy actor writes integer action indices: give n_actions as an int or a Categorical "
            f"spec, got {type(n_actions).__name__}"
        )
    return check_count(n_actions, "n_actions (or a Categorical spec)")
