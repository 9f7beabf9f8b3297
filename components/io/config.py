"""Recipe configuration: the fields every recipe shares, and config -> command line.

A recipe declares its settings as a dataclass that subclasses :class:`BaseConfig`,
with a docstring under each field::

    @dataclasses.dataclass
    class Config(BaseConfig):
        task: str = "gridworld"
        max_sweeps: int = 1000
        \"\"\"Stop after this many sweeps over the states.\"\"\"

        def __post_init__(self):
            super().__post_init__()  # the shared fields' checks (--seed, ...)
            if self.max_sweeps < 1:
                raise ValueError(f"--max-sweeps must be at least 1, got {self.max_sweeps}")

:func:`parse_config` turns it into a command line with ``tyro``: ``max_sweeps`` becomes
``--max-sweeps`` (``--max_sweeps`` is accepted too), and the field docstrings become the
``--help`` text.

Defaults are small: the default command of every recipe shows the algorithm working in under a minute on
a 2-core CPU. A reproduction at full size is a named :class:`Preset`, a list of flags kept in the
config's ``PRESETS``; ``--preset book`` puts the preset's flags before the command line's, so a flag
given on the command line overrides the preset's value (``--preset book --runs 10``)::

    PRESETS: ClassVar[dict[str, Preset]] = {
        "book": Preset(("--episodes", "500", "--runs", "100"), "S&B Figure 6.4, 100 runs x 500 episodes"),
    }

Presets belong to the config class that declares them: a recipe whose ``Config`` subclasses another
recipe's does not inherit its presets (they name that recipe's figures), see :func:`presets_of`.

Every ``__post_init__`` calls ``super().__post_init__()`` first, so the shared fields are checked once, in
:meth:`BaseConfig.__post_init__`. Values are checked with the components' own checks
(:mod:`components.checks`, e.g. ``check_positive(self.lr, "--lr")``), so a bad value is refused at parse
time, before the run folder exists, with the message the component would give.
"""

from __future__ import annotations

import dataclasses
import inspect
import pathlib
import sys
from typing import ClassVar

import tyro

from components.checks import check_allocation, check_positive, check_seed

from .loggers import LoggerName, check_loggers

__all__ = ["BaseConfig", "ENGINES", "FiniteTaskConfig", "PlanningConfig", "Preset", "TDControlConfig", "TabularTaskConfig",
           "check_tables_fit", "parse_config", "preset_argv", "presets_of"]


@dataclasses.dataclass(frozen=True)
class Preset:
    """A named set of flags that reproduces a result at full size (``--preset <name>``).

    ``flags`` are command-line tokens, exactly as a user would type them after the recipe's name;
    ``about`` says in one line what the preset reproduces (a book figure, a benchmark). How long each
    preset takes on the reference machine is measured by ``benchmarks/recipe_times.py`` and shown in the
    docs (``docs/recipe_times.json``, the table of ``docs/cli.rst``), not written here.
    """

    flags: tuple[str, ...]
    about: str

    def command(self, recipe: str) -> str:
        """The full command this preset stands for, e.g. ``python -m recipes sarsa --episodes 500``."""
        return " ".join(("python -m recipes", recipe, *self.flags))


@dataclasses.dataclass
class BaseConfig:
    """Fields every recipe shares."""

    PRESETS: ClassVar[dict[str, Preset]] = {}
    """The recipe's named reproductions (``--preset <name>``); empty when the defaults are the reproduction.
    Not inherited: read them with :func:`presets_of`."""

    task: str = ""
    """Which task (environment) to run on. Each recipe sets its own default."""

    seed: int = 0
    """Random seed in [0, 2**63 - 1]. The same seed on the same machine gives the same numbers."""

    out: pathlib.Path | None = None
    """Output folder. Default: runs/<recipe>/<task>-seed<seed>. A used folder is never overwritten: the run goes to <folder>-1, <folder>-2, ... instead."""

    progress: bool = True
    """Show progress bars (on stderr)."""

    logger: tuple[LoggerName, ...] = ("csv",)
    """Where the metrics go besides metrics.csv (always written): csv (nothing else), tensorboard (<out>/tensorboard), wandb (<out>/wandb, offline unless WANDB_MODE is set); several at once: --logger tensorboard wandb. tensorboard and wandb need pip install -e ".[tracking]"."""

    preset: str | None = None
    """Named full-size settings (a book figure, a benchmark): its flags come first, so flags on the command line override them. The recipe's presets are listed at the top of --help."""

    def __post_init__(self):
        check_seed(self.seed, "--seed")
        if self.preset is not None and self.preset not in presets_of(type(self)):
            raise ValueError(_unknown_preset(type(self), self.preset))


def presets_of(config_cls: type) -> dict[str, Preset]:
    """The presets ``config_cls`` declares itself (its own ``PRESETS``), not those of a parent config."""
    return vars(config_cls).get("PRESETS", {})


def _unknown_preset(config_cls: type, name: str) -> str:
    presets = presets_of(config_cls)
    if not presets:
        return f"--preset {name!r}: this recipe has no presets (its defaults are the reproduction)"
    return f"--preset must be one of {', '.join(presets)}, got {name!r}"


def preset_argv(config_cls: type, argv: list[str]) -> list[str]:
    """``argv`` with the flags of the ``--preset`` it names (the last one, if several) put in front.

    Raises ``ValueError`` naming the presets for an unknown name; ``argv`` without ``--preset`` is
    returned unchanged.
    """
    name = None
    for i, token in enumerate(argv):
        if token == "--preset" and i + 1 < len(argv):
            name = argv[i + 1]
        elif token.startswith("--preset="):
            name = token.split("=", 1)[1]
    if name is None or name == "None":
        return list(argv)
    presets = presets_of(config_cls)
    if name not in presets:
        raise ValueError(_unknown_preset(config_cls, name))
    return [*presets[name].flags, *argv]


def _presets_help(config_cls: type, recipe: str) -> str:
    presets = presets_of(config_cls)
    if not presets:
        return ""
    lines = ["Presets (--preset <name>; flags given on the command line override the preset's):"]
    for name, preset in presets.items():
        lines.append(f"  {name}: {preset.about}\n    = {preset.command(recipe)}")
    return "\n".join(lines)


@dataclasses.dataclass
class DeviceConfig(BaseConfig):
    """Fields of the recipes that train networks: the device they learn on (:mod:`components.loops.devices`)."""

    device: str = "auto"
    """Where the networks learn: auto (a CUDA GPU if torch sees one, else Apple's mps if available, else the CPU), cpu, cuda, cuda:N or mps. The envs step on the CPU, and a CPU copy of the policy acts in them."""

    def __post_init__(self):
        super().__post_init__()
        self.torch_device()  # an unknown or unavailable device: one line naming what this machine has

    def torch_device(self):
        """``--device`` as the ``torch.device`` it names on this machine (``auto`` resolved)."""
        from components.loops.devices import resolve_device

        return resolve_device(self.device, "--device")


@dataclasses.dataclass
class FiniteTaskConfig(BaseConfig):
    """Fields of recipes that run on a built-in finite MDP (``components.envs.list_tasks()``)."""

    task: str = "gridworld-4x3"
    """Finite-MDP task: gridworld-4x3, gridworld-4x3-exit, windy-gridworld, cliff-walking, random-walk-19, blackjack, ..."""

    gamma: float | None = None
    """Discount factor in [0, 1]. Default: the task's own (1 for the 4x3 grid, 0.9 for its exit variant)."""

    def __post_init__(self):
        from components.checks import check_discount
        from components.envs import TASKS

        super().__post_init__()
        if self.task not in TASKS:
            raise ValueError(f"--task {self.task!r} is not a finite-MDP task (this recipe needs the task's exact model); "
                             f"choose one of {', '.join(TASKS)}")
        if self.gamma is not None:
            check_discount(self.gamma, "--gamma")


@dataclasses.dataclass
class TabularTaskConfig(FiniteTaskConfig):
    """Fields of tabular learning recipes, which also run on continuous tasks through discretization
    (:func:`components.envs.make_tabular_env`)."""

    state_bins: int = 6
    """Continuous tasks only: uniform cells per observation dimension (cartpole's 5 dimensions at 6: 7776 states)."""

    action_bins: int = 3
    """Continuous actions only: values per action dimension, the bounds included (3: {low, middle, high})."""

    action_repeat: int = 1
    """dm-control tasks only: control steps per agent step (the action is repeated, the rewards summed)."""

    video: bool = False
    """dm-control tasks: after training, film one episode of run 0's greedy policy as greedy_policy.gif."""

    def __post_init__(self):
        from components.checks import check_discount
        from components.envs import task_kind

        BaseConfig.__post_init__(self)  # not FiniteTaskConfig's: these tasks need not be finite MDPs
        try:
            kind = task_kind(self.task)
        except ValueError as error:
            raise ValueError(f"--task: {error}") from None
        if self.video and kind != "dm_control":
            raise ValueError(f"--video needs a dm-control task (they render headless); {self.task!r} does not render")
        if self.gamma is not None:
            check_discount(self.gamma, "--gamma")
        if self.state_bins < 1:
            raise ValueError(f"--state-bins must be at least 1, got {self.state_bins}")
        if self.action_bins < 2:
            raise ValueError(f"--action-bins must be at least 2 (the two bounds), got {self.action_bins}")
        check_counts(("--action-repeat", self.action_repeat))
        if self.action_repeat != 1 and kind != "dm_control":
            raise ValueError(f"--action-repeat applies to dm-control tasks; {self.task!r} is not one")


ENGINES = ("composed", "fused")
"""The engines of tabular TD control: the kit's modules stepped by run_online_control, or one compiled step."""


@dataclasses.dataclass
class TDControlConfig(TabularTaskConfig):
    """Fields of the tabular TD-control recipes (sarsa, expected_sarsa, q_learning, nstep_sarsa, sarsa_lambda):
    :func:`components.loops.build_tabular_control`'s settings, the budget and the engine. Each recipe
    subclasses it with its own defaults and presets."""

    task: str = "windy-gridworld"
    """Task: a finite MDP (windy-gridworld, Example 6.5; cliff-walking, Example 6.6; ...), or a continuous one
    (mountain-car, CartPole-v1, cartpole-balance, ...) through state and action discretization."""

    bootstrap: str = "sarsa"
    """Bootstrap of the TD target: sarsa (Q(S', A')), expected_sarsa (Σ π(a|S') Q(S', a)) or q_learning (max_a Q(S', a))."""

    n_steps: int = 1
    """n of the n-step return (1 = one-step TD)."""

    episodes: int = 50
    """Budget: episodes per run."""

    runs: int = 10
    """Independent runs (agents), stepped as one batch."""

    alpha: float = 0.5
    """Step size α."""

    epsilon: float = 0.1
    """Exploration rate ε of the ε-greedy behaviour policy."""

    init: float = 0.0
    """Initial value of every Q(s, a) (positive values explore optimistically)."""

    max_steps: int = 1_000_000
    """Safety cap on batched env steps (a policy that never reaches the goal stops here)."""

    engine: str = "composed"
    """composed: the kit's modules and losses stepped by run_online_control (any task, n-step); fused: one
    compiled step on bare tensors (finite MDPs, one-step targets; compiling first takes a while, once per shape)."""

    def __post_init__(self):
        from components.checks import check_finite_number, check_interval, check_unit_interval
        from components.envs import task_kind
        from components.objectives import BOOTSTRAPS

        super().__post_init__()
        if self.bootstrap not in BOOTSTRAPS:
            raise ValueError(f"--bootstrap must be one of {', '.join(BOOTSTRAPS)}, got {self.bootstrap!r}")
        if self.engine not in ENGINES:
            raise ValueError(f"--engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.engine == "fused" and (task_kind(self.task) != "finite" or self.n_steps != 1):
            raise ValueError(f"--engine fused runs one-step targets on finite MDPs; got --task {self.task} "
                             f"--n-steps {self.n_steps} (use --engine composed)")
        check_interval(self.alpha, "--alpha", 0, 1, open_low=True)
        check_unit_interval(self.epsilon, "--epsilon")
        check_finite_number(self.init, "--init")
        check_counts(("--n-steps", self.n_steps), ("--episodes", self.episodes), ("--runs", self.runs),
                     ("--max-steps", self.max_steps))
        check_tables_fit("--runs", self.runs, self.task, "S, A")


@dataclasses.dataclass
class PlanningConfig(FiniteTaskConfig):
    """Fields of the dynamic-programming recipes."""

    tol: float = 1e-8
    """Stop when no state's value changes by more than this in one sweep."""

    def __post_init__(self):
        super().__post_init__()
        check_positive(self.tol, "--tol")


def check_counts(*flags: tuple[str, int | None], minimum: int = 1) -> None:
    """Raise ``ValueError`` naming the first ``(flag, value)`` pair whose value is below ``minimum``.

    The recipes' budgets and sizes (``--episodes``, ``--runs``, ...) are checked this way in ``__post_init__``;
    ``None`` (an optional flag left at its default) is not checked.
    """
    for flag, value in flags:
        if value is not None and value < minimum:
            raise ValueError(f"{flag} must be at least {minimum}, got {value}")


def check_tables_fit(flag: str, runs: int | None, task: str, per_run: str = "S, A") -> None:
    """Refuse, at parse time, a number of independent runs whose tables do not fit in this machine's memory.

    ``per_run`` is what one run keeps, in the task's sizes: ``"S"`` (a V-table), ``"S, A"`` (a Q-table) or
    ``"S, A, S"`` (a model's counts). The limit is the machine's physical memory
    (:func:`components.checks.check_allocation`); tables are counted as float32 (4 bytes an entry), a lower
    bound of what the run needs. Finite-MDP tasks only: the size of a discretized task is known once it is
    built (the tables' own check then refuses it).
    """
    from components.envs import TASKS

    if task not in TASKS or runs is None:
        return
    env = TASKS[task].build()
    sizes = {"S": env.n_states, "A": env.n_actions}
    shape = [runs, *(sizes[name.strip()] for name in per_run.split(","))]
    check_allocation(shape, 4, f"{flag} {runs} (tables [runs, {per_run}])", hint=f"use a smaller {flag}")


def _default_prog(config_cls: type) -> str | None:
    """``python -m recipes <name>`` when the config lives in ``recipes.<name>``, else None.

    None lets tyro use its own default (the script name).
    """
    module = getattr(config_cls, "__module__", "") or ""
    if module.startswith("recipes."):
        return "python -m recipes " + module.split(".", 1)[1]
    return None


def parse_config(
    config_cls: type,
    argv: list[str] | None = None,
    *,
    prog: str | None = None,
    description: str | None = None,
):
    """Build a ``config_cls`` instance from command-line arguments.

    Args:
        config_cls: a dataclass, usually a subclass of :class:`BaseConfig`.
        argv: the arguments, without the program name, e.g. ``["--seed", "3"]``.
            ``None`` reads ``sys.argv[1:]``.
        prog: program name shown in ``--help``. Default: ``python -m recipes <name>`` for a
            config defined in ``recipes/<name>.py``.
        description: text at the top of ``--help``. Default: the dataclass docstring.

    Returns:
        The config instance.

    Raises:
        SystemExit: code 0 after ``--help``; code 2 for an unknown flag, a value of the wrong
            type, or a ``ValueError`` raised by the config's ``__post_init__``. The error is
            printed as a short message, not a traceback. Write ``__post_init__`` messages so
            they name the flag, e.g. ``"--gamma must be in [0, 1], got 1.5"``.
    """
    if argv is None:
        argv = sys.argv[1:]
    if prog is None:
        prog = _default_prog(config_cls)
    presets_help = _presets_help(config_cls, (prog or "").removeprefix("python -m recipes ") or "<recipe>")
    if presets_help:
        description = f"{description or inspect.getdoc(config_cls) or ''}\n\n{presets_help}"
    try:
        argv = preset_argv(config_cls, list(argv))
        # tyro itself catches ValueError from the dataclass constructor (__post_init__),
        # prints it in a box naming the config, and exits with code 2.
        config = tyro.cli(config_cls, args=argv, prog=prog, description=description)
        check_loggers(getattr(config, "logger", ()))  # --logger: a missing tracking package stops here
        return config
    except ValueError as error:
        # Safety net in case a tyro version lets the ValueError through.
        name = prog or "recipe"
        print(f"{name}: error: {error}\nFor the list of flags, see {name} --help", file=sys.stderr)
        raise SystemExit(2) from error
