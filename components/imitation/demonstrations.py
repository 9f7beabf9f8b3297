"""Demonstrations: states labelled with the expert's action, in a ``torchrl.data`` buffer, counted, saved and loaded.

Lecture note 004: "collect data through expert demonstration -- sequence of states and actions
``s_0, a_0, s_1, a_1, …``". Whoever drives -- the expert (behaviour cloning) or a mixture of the expert and
the learner (DAgger) -- every visited state is labelled with the *expert's* action. One labelled state is
one expert label: the budget that behaviour cloning and DAgger are compared at.

:class:`Demonstrations` keeps the labelled states in a TorchRL buffer
(:func:`~components.data.make_replay_buffer`: a ``TensorDictReplayBuffer`` on a ``LazyTensorStorage``),
one sample along the storage's first dimension, every sample a tensordict of the runs' batch
``run_shape`` (independent runs each have a dataset of their own, of the same size). :attr:`Demonstrations.data`
reads them back as one TensorDict ``[*run_shape, N]``, samples last (the kit's layout: time, or samples, is
the last batch dimension); :attr:`Demonstrations.labels` is ``N``, the expert labels of each run.

Keys: ``observation`` (the state), ``action`` (the expert's label), ``behaviour_action`` (the action actually
taken there; the expert's own when it drove), ``action_probabilities`` where the expert has them, and
``expert_acted`` where the acting policy says who drove (DAgger's :class:`~components.imitation.dagger.MixturePolicy`).

:func:`collect_demonstrations` runs a policy in an environment for a number of steps (one TorchRL rollout,
episodes restarting as they end) and labels every visited state with the expert.
:meth:`Demonstrations.save` / :meth:`Demonstrations.load` write and read one file of plain tensors
(``torch.load(weights_only=True)``: saved files are data, never code).
"""

from __future__ import annotations

import pathlib

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from components.checks import check_count
from components.data.replay import make_replay_buffer

__all__ = ["Demonstrations", "collect_demonstrations", "DEMONSTRATION_FORMAT"]

DEMONSTRATION_FORMAT = "rl-lecture-kit demonstrations v1"
"""The ``format`` entry of a saved :class:`Demonstrations` file."""


class Demonstrations:
    """Expert-labelled states of ``run_shape`` independent runs, in a TorchRL buffer of ``capacity`` samples per run.

    Args:
        capacity: the most labelled states each run can hold (the buffer refuses to overwrite old ones).
        run_shape: the runs' batch shape, e.g. ``(n_runs,)``; ``()`` for one dataset.

    Raises:
        ValueError: ``capacity`` not an integer >= 1; (when extended) more samples than ``capacity``, a batch
            without ``observation`` or ``action``, or one of another run shape.
    """

    def __init__(self, capacity: int, run_shape=()):
        self.capacity = check_count(capacity, "capacity")
        self.run_shape = torch.Size(run_shape)
        self.buffer = make_replay_buffer(self.capacity, 1)

    def __len__(self) -> int:
        return len(self.buffer)

    @property
    def labels(self) -> int:
        """``N``, the number of expert labels (labelled states) of each run."""
        return len(self.buffer)

    def extend(self, samples: TensorDictBase) -> None:
        """Add labelled states ``[*run_shape, k]`` (samples last) holding at least ``observation`` and ``action``."""
        if not isinstance(samples, TensorDictBase):
            raise ValueError(f"samples must be a TensorDict [*run_shape, k], got {type(samples).__name__}")
        for key in ("observation", "action"):
            if key not in samples.keys():
                raise ValueError(f"samples must hold {key!r} (the state and the expert's label), got keys "
                                 f"{sorted(map(str, samples.keys()))}")
        if samples.batch_dims != len(self.run_shape) + 1 or samples.batch_size[:-1] != self.run_shape:
            raise ValueError(f"samples must have batch shape [*run_shape, k] = [{', '.join(map(str, self.run_shape))}"
                             f"{', ' if self.run_shape else ''}k], got {list(samples.batch_size)}")
        k = samples.batch_size[-1]
        if len(self) + k > self.capacity:
            raise ValueError(f"Demonstrations of capacity {self.capacity} cannot take {k} more labelled states "
                             f"(it holds {len(self)}): make capacity larger")
        if k:
            self.buffer.extend(samples.permute(-1, *range(samples.batch_dims - 1)).contiguous())

    @property
    def data(self) -> TensorDictBase:
        """All labelled states as one TensorDict ``[*run_shape, N]`` (a copy), samples last."""
        stored = self.buffer.storage[: len(self)]
        stored = stored.exclude("index") if "index" in stored.keys() else stored
        return stored.permute(*range(1, stored.batch_dims), 0).contiguous()

    def require_labels(self, name: str = "demonstrations") -> None:
        """Raise a ValueError naming ``name`` if there is no labelled state (training on nothing)."""
        if len(self) == 0:
            raise ValueError(f"{name} is empty: there is no expert label to learn from; collect demonstrations "
                             f"first (collect_demonstrations, or a DAgger round)")

    def save(self, path: str | pathlib.Path) -> pathlib.Path:
        """Write the labelled states to ``path`` as plain tensors (one ``torch.save`` file); returns the path."""
        path = pathlib.Path(path)
        data = self.data if len(self) else TensorDict({}, batch_size=[*self.run_shape, 0])
        torch.save({"format": DEMONSTRATION_FORMAT, "capacity": self.capacity, "run_shape": list(self.run_shape),
                    "data": data.to_dict()}, path)
        return path

    @classmethod
    def load(cls, path: str | pathlib.Path) -> "Demonstrations":
        """Read a file written by :meth:`save` (``weights_only=True``: nothing is unpickled but tensors)."""
        saved = torch.load(pathlib.Path(path), weights_only=True)
        if not isinstance(saved, dict) or saved.get("format") != DEMONSTRATION_FORMAT:
            raise ValueError(f"{path} is not a demonstrations file (no format {DEMONSTRATION_FORMAT!r})")
        demonstrations = cls(saved["capacity"], saved["run_shape"])
        if saved["data"]:
            data = TensorDict.from_dict(saved["data"], batch_dims=len(saved["run_shape"]) + 1, auto_batch_size=True)
            demonstrations.extend(data)
        return demonstrations


def collect_demonstrations(env, expert: TensorDictModuleBase, steps: int, *, policy=None,
                           into: Demonstrations | None = None, capacity: int | None = None) -> Demonstrations:
    """Run ``policy`` (default: the expert) in ``env`` for ``steps`` steps and label every visited state with ``expert``.

    One TorchRL rollout, ``env.rollout(steps, policy, break_when_any_done=False)``: it starts with a reset and
    restarts the copies whose episodes end, so each of the env's ``batch_size`` copies (one per run) visits
    exactly ``steps`` states. Each visited state ``s_t`` is stored with the expert's action ``expert(s_t)`` as
    ``action`` and the action taken there as ``behaviour_action``.

    Args:
        env: a TorchRL env (e.g. a :class:`~components.envs.FiniteMDP` with ``batch_size=[n_runs]``).
        expert: an :class:`~components.imitation.experts.Expert` (or any module writing ``action``).
        steps: the states visited, and so the expert labels added, per run.
        policy: the module that acts (writes ``action``); default the expert (behaviour cloning's data).
        into: a :class:`Demonstrations` to add to (DAgger's aggregation); default a new one.
        capacity: the new dataset's capacity (default ``steps``); ignored with ``into``.

    Returns:
        the dataset, ``into`` itself when given.
    """
    steps = check_count(steps, "steps")
    run_shape = torch.Size(env.batch_size)
    if into is None:
        into = Demonstrations(steps if capacity is None else capacity, run_shape)
    rollout = env.rollout(steps, policy if policy is not None else expert, break_when_any_done=False)
    visited = TensorDict({"observation": rollout.get("observation"),
                          "behaviour_action": rollout.get("action")}, batch_size=rollout.batch_size)
    if "expert_acted" in rollout.keys():  # written by DAgger's MixturePolicy: who drove at each step
        visited.set("expert_acted", rollout.get("expert_acted"))
    labelled = expert(rollout.select(*getattr(expert, "in_keys", ["observation"])).clone())
    visited.set("action", labelled.get("action"))
    if "action_probabilities" in labelled.keys():
        visited.set("action_probabilities", labelled.get("action_probabilities"))
    into.extend(visited)
    return into
