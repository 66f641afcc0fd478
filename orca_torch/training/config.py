"""One dataclass for a training run; the ``orca-torch train`` flags are generated from it.

Every default lives here, once: :class:`TrainConfig`'s fields carry their help text in
``metadata``, :func:`add_config_arguments` turns them into argparse flags and
:func:`config_from_args` back into a config, remembering which flags were given (a resumed
run refuses flags that contradict its saved config). :meth:`TrainConfig.validate` checks
every value before any slow setup and says which flag is wrong and what it expects.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from orca_torch.rewards.spec import RewardSpec

if TYPE_CHECKING:
    import torch

__all__ = [
    "GAIfOConfig",
    "TrainConfig",
    "add_config_arguments",
    "prepare_config",
    "resolve_config",
    "config_differences",
    "config_from_args",
    "ends_on_fall",
    "parse_agent_options",
    "parse_misaligned",
    "resolve_device",
    "same_setting",
]

LOGGERS = ("csv", "tensorboard", "wandb", "mlflow")
# --episode-end -> whether a fall ends an episode (None: the task's rule)
EPISODE_ENDS = {"task": None, "fall": True, "horizon": False}
MAX_SEED = 2**32 - 1
# parallel envs are one process each (TorchRL's ParallelEnv)
MAX_ENVS = 64
# fields that never change what a run computes: two runs differing only in these are one
# run (and saved configs of earlier versions lack checkpoint_minutes and device): a run
# resumes on another device
RUN_INDEPENDENT = frozenset({"progress_bar", "threads", "logger", "checkpoint_minutes", "out",
                             "device"})
# fields a resumed run may change: those, and steps (a resume may run longer)
RESUMABLE_CHANGES = (RUN_INDEPENDENT - {"out"}) | {"steps"}


@dataclass(frozen=True)
class GAIfOConfig:
    """Options of ``--reward gaifo`` (``--gaifo-opt KEY=VALUE``).

    Attributes:
        hidden: width of the discriminator's hidden layers.  depth: their number.
        lr: Adam learning rate of the discriminator.
        grad_penalty: weight of GAILLoss's gradient penalty (0: none, the default; weight 10
            kept the discriminator near chance on a direction-of-motion test where 0-1
            separated the classes, see :mod:`orca_torch.gaifo`).
        reward: the reward of D: ``"gail"`` (-log(1 - D)), ``"airl"`` (log D - log(1 - D))
            or ``"log_d"`` (log D); see :data:`orca_torch.gaifo.GAIFO_REWARDS`.
        update_every: policy updates per discriminator update (each on a fresh learner
            batch sampled from the replay buffer).

    On Metaworld from one demo these defaults learn nothing: the discriminator separates
    learner from demo at accuracy 1.0 within 10k steps and the GAIL reward falls to ~1e-14
    (door-close, 3 seeds, README). ``grad_penalty=10, reward="airl"`` (as in DAC, Kostrikov
    et al. 2019) keeps a signal and learned door-close; the protocol's comparison uses it.
    The defaults stay as they are because saved configs record only the options given.
    """

    hidden: int = 256
    depth: int = 2
    lr: float = 3e-4
    grad_penalty: float = 0.0
    reward: str = "gail"
    update_every: int = 1


def _opt(default: Any, help: str, **meta: Any) -> Any:
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata={"help": help,
                                                                             **meta})
    return field(default=default, metadata={"help": help, **meta})


@dataclass
class TrainConfig:
    """Everything a run needs; saved as ``config.json`` in the run directory."""

    task: str = _opt("door-close-v3", "task name (see 'orca-torch demos collect --help')")
    reward: str = _opt(
        "orca",
        "reward: a method (orca, temporal_ot, ot, dtw, threshold, final_frame, even), a "
        "schedule such as 'temporal_ot:500000,orca', 'gaifo' (a learned discriminator "
        "reward) or 'env' (the task's own dense reward, an oracle)",
    )
    demos: list[str] = _opt(
        [], "demo file (repeat for several demos, max-pooled per trajectory); default: "
        "collect the scripted expert's demo", flag="--demo", metavar="PATH",
    )
    misaligned: str | None = _opt(
        None, "misalign the demo(s) first: SPEED:LEVEL with SPEED fast, slow or mixed and "
        "LEVEL 1-5, e.g. fast:2", metavar="SPEED:LEVEL",
    )
    demo_seed: int = _opt(1000, "seed of a collected demo (the learner's scenes differ)")
    num_demos: int = _opt(
        1, "demos to collect when no --demo is given (seeds demo_seed, demo_seed+1, ...; "
        "misaligned with a different seed each)",
    )
    agent: str = _opt("sac", "agent: sac (state) or drqv2 (pixels)", choices=("sac", "drqv2"))
    episode_end: str = _opt(
        "task", "when a Humanoid episode ends: task (the task's rule), fall (when the body "
        "falls, as Humanoid-v5) or horizon (always at the horizon). Metaworld episodes always "
        "run to the horizon", choices=tuple(EPISODE_ENDS),
    )
    steps: int = _opt(1_000_000, "env (agent) steps")
    seed: int = _opt(0, "seed of the run (>= 0)")
    num_envs: int = _opt(1, "parallel envs (TorchRL ParallelEnv)")
    eval_every: int = _opt(10_000, "env steps between evaluations")
    eval_episodes: int = _opt(10, "episodes per evaluation")
    checkpoint_every: int = _opt(50_000, "env steps between checkpoints")
    checkpoint_minutes: float = _opt(
        10.0, "also checkpoint after this many minutes of training since the last checkpoint "
        "(whichever of this and --checkpoint-every comes first; 0: steps only). It does not "
        "change what the run learns: a resume replays the rest of the segment exactly. "
        "Only where episodes have a fixed length (Metaworld; Humanoid with --episode-end "
        "horizon)",
        metavar="MINUTES",
    )
    tau: float | None = _opt(
        None, "ORCA temperature (default 10 on Metaworld state features); only with a scale "
        "that uses it (first_episode, bounded, none, a number): progress and calibrated set "
        "the temperature from the demo's costs"
    )
    scale: str = _opt(
        "auto",
        "reward scale: auto (progress for orca, first_episode for the others), "
        "first_episode (the paper's 10 / |first episode's summed reward|), "
        "bounded (ORCA's per-subgoal geometric mean), calibrated (ORCA at a temperature set "
        "by the demo's own costs, tau cancels), progress (a sharper calibrated ORCA plus the "
        "in-order progress so far; both times a first-episode factor, with a bounded range), "
        "none, or a number > 0",
        metavar="auto|first_episode|bounded|calibrated|progress|none|FLOAT",
    )
    reward_limit: float = _opt(
        1e4, "stop with an error when a scaled reward exceeds this (never clipped)"
    )
    context: int = _opt(3, "cost context window K (TemporalOT's; 1 = none)")
    metric: str = _opt("auto", "cost metric: auto (euclidean on state features, cosine on "
                       "frame features as in the paper), euclidean, sqeuclidean or cosine",
                       choices=("auto", "euclidean", "sqeuclidean", "cosine"))
    pixel_size: int = _opt(84, "DrQ-v2 frame size")
    reward_input: str = _opt(
        "state", "what the sequence reward compares: state (the task's state features, fast "
        "on a CPU) or pixels (the paper's setting: frames of the demo and of the learner at "
        "--reward-size from the task's camera, through a frozen ResNet-50, layer 4; the "
        "learner's frames come from the same render as DrQ-v2's)",
        choices=("state", "pixels"),
    )
    reward_size: int = _opt(224, "frame size of --reward-input pixels (the paper's: 224)")
    shadows: bool = _opt(
        True, "render without shadows and reflections (Metaworld; about 4.6x faster software "
        "rendering, 0.028 against 0.13 s a frame; demos are rendered the same way). Not the "
        "paper's frames: check the reward's ranking first (benchmarks/render_lite.py)",
        flag="--no-shadows",
    )
    lite_render: bool = _opt(
        False, "render for speed on a software rasterizer (Metaworld): the heavy meshes "
        "simplified and no multisample antialiasing (about 2-3x faster again at 64 px; the "
        "edges of objects drawn by whole pixels; demos are rendered the same way). The "
        "simulation is unchanged",
    )
    encoder: str | None = _opt(
        None, "--reward-input pixels: the frame encoder: a file from 'orca-torch encoder "
        "train' (trained on the task's frames; its render settings must be the run's), "
        "resnet50 (ImageNet weights, fetched once into torch's hub cache), resnet50:random "
        "(tests: not the paper's rewards), an http(s):// or file:// URL or a file of "
        "torchvision resnet50 weights, or a TorchScript file (float (M, 3, H, W) frames in "
        "[0, 1] in, (M, F) out)", metavar="FILE|NAME|URL",
    )
    encoder_weights: str | None = _opt(
        None, "the former --encoder for ResNet-50 weights: a torchvision resnet50 weights "
        "file, or 'random' (same as --encoder resnet50:random)", metavar="FILE|random",
    )
    agent_options: dict[str, Any] = _opt(
        {}, "override an agent hyperparameter, e.g. hidden=256 (repeatable)",
        flag="--agent-opt", metavar="KEY=VALUE",
    )
    gaifo_options: dict[str, Any] = _opt(
        {}, "override a GAIfO option, e.g. update_every=2 or grad_penalty=1 (repeatable)",
        flag="--gaifo-opt", metavar="KEY=VALUE",
    )
    fast: bool = _opt(False, "smaller CPU agent (SAC 2x256, batch 256, lr 3e-4, 1 update/step)")
    threads: int | None = _opt(
        None, "torch threads (default: 1 on a CPU, as the protocol's runs: on a 2-core machine "
        "a second thread gained little when quiet and made updates many times slower under "
        "load, README 'Training'; the torch default on CUDA)")
    device: str = _opt(
        "auto", "where the agent, its updates, the replay buffer's samples (state agents) and "
        "the reward run: auto (CUDA when available, else the CPU), cpu, cuda or cuda:N. The "
        "envs step on the CPU; it is not part of the run (a run resumes on another device)",
        metavar="auto|cpu|cuda|cuda:N",
    )
    progress_bar: bool = _opt(True, "hide the progress bar", flag="--no-progress")
    max_abs_q: float = _opt(1e5, "stop with an error when |Q| exceeds this")
    logger: str = _opt("csv", "extra logger beside log.csv (csv: none)", choices=LOGGERS)
    out: str | None = _opt(None, "run directory (default runs/TASK-REWARD-sSEED)")

    # ------------------------------------------------------------------------------ helpers
    @property
    def reward_spec(self) -> RewardSpec:
        """``reward`` and ``scale`` parsed (once per value: the run's strings are parsed
        here and nowhere else)."""
        return self._parsed("reward_spec", (self.reward, self.scale),
                            lambda: RewardSpec.parse(self.reward, self.scale))

    @property
    def gaifo(self) -> GAIfOConfig:
        """The GAIfO options of ``--gaifo-opt`` over :class:`GAIfOConfig`'s defaults."""
        key = tuple(sorted(self.gaifo_options.items(), key=lambda kv: kv[0]))
        return self._parsed("gaifo", repr(key),
                            lambda: GAIfOConfig(**parse_gaifo_options(self.gaifo_options)))

    @property
    def ends_on_fall(self) -> bool | None:
        """``episode_end`` as the envs take it: True (a fall ends an episode), False (only the
        horizon does) or None (the task's rule)."""
        return ends_on_fall(self.episode_end)

    @property
    def misalignment(self) -> tuple[str, int] | None:
        """``misaligned`` parsed: ``(speed, level)``, or None for the demo as recorded. A
        config saved by an earlier version may read ``"fast"`` (level 1); the command line
        refuses that (:meth:`validate`)."""
        if not self.misaligned:
            return None
        return self._parsed("misalignment", self.misaligned,
                            lambda: parse_misaligned(self.misaligned, saved=True))

    def replace(self, **changes: Any) -> TrainConfig:
        """``dataclasses.replace``, keeping what was parsed: each parsed value is keyed by the
        fields it was parsed from, so one that a change touches is parsed again."""
        new = dataclasses.replace(self, **changes)
        new.__dict__["_parsed_cache"] = dict(self.__dict__.get("_parsed_cache", {}))
        return new

    def _parsed(self, name: str, key: Any, parse: Any) -> Any:
        cache = self.__dict__.setdefault("_parsed_cache", {})
        if name not in cache or cache[name][0] != key:
            cache[name] = (key, parse())
        return cache[name][1]

    @property
    def cost_metric(self) -> str:
        """``metric`` resolved: ``auto`` is euclidean on state features, cosine on frame
        features (the paper's)."""
        return resolve_metric(self.metric, self.reward_input)

    def _check_reward_input(self, spec: RewardSpec) -> None:
        if self.reward_input not in ("state", "pixels"):
            raise ValueError(f"--reward-input must be 'state' or 'pixels', got "
                             f"{self.reward_input!r}.")
        if isinstance(self.reward_size, bool) or not isinstance(self.reward_size, int) or (
                self.reward_size < 8):
            raise ValueError(f"--reward-size must be an integer >= 8, got {self.reward_size!r}.")
        renders = self.reward_input != "state" or self.pixel_agent
        for flag, given in (("--no-shadows", not self.shadows),
                            ("--lite-render", self.lite_render)):
            if given and not renders:
                raise ValueError(f"{flag} changes how frames are rendered, and this run "
                                 f"renders none (a state agent with a state reward); drop it.")
        if self.encoder is not None and self.encoder_weights is not None:
            raise ValueError("--encoder and --encoder-weights both name the frame encoder; "
                             "give --encoder only.")
        if self.reward_input == "state":
            if self.encoder_spec is not None:
                raise ValueError("--encoder is the frame encoder's, for --reward-input "
                                 "pixels; drop it or add --reward-input pixels.")
            return
        if spec.kind != "sequence":
            what = ("learns its own features of the states" if spec.kind == "gaifo"
                    else "is the task's own reward")
            raise ValueError(
                f"--reward-input pixels is for the sequence rewards (orca, temporal_ot, ...): "
                f"--reward {self.reward} {what}; drop --reward-input pixels.")
        spec = self.encoder_spec
        if spec is None:
            raise ValueError(
                "--reward-input pixels needs a frame encoder: --encoder FILE (trained on the "
                "task's frames by 'orca-torch encoder train', a torchvision resnet50 weights "
                "file or a TorchScript file), --encoder resnet50 (ImageNet weights, fetched "
                "once), or --encoder resnet50:random (a test: not the paper's rewards).")
        self.check_encoder()

    @property
    def encoder_spec(self) -> str | None:
        """The frame encoder as :func:`~orca_torch.encoder_files.load_encoder` takes it
        (``--encoder``, or the former ``--encoder-weights``)."""
        if self.encoder is not None:
            return self.encoder
        if self.encoder_weights is None:
            return None
        return "resnet50:random" if self.encoder_weights == "random" else self.encoder_weights

    def check_encoder(self) -> dict[str, Any] | None:
        """Checks ``--encoder`` before the run starts, with the reason in words: a file that
        exists; for an encoder trained by ``orca-torch encoder train``, that what it
        records (task, camera, frame size, render settings) is this run's. Returns that
        record (None for the other encoders)."""
        from orca_torch.encoder_files import ENCODER_NAMES

        spec = self.encoder_spec
        if spec is None or spec in ENCODER_NAMES or spec.startswith(
                ("http://", "https://", "file://")):
            return None
        path = Path(spec)
        if not path.is_file():
            raise ValueError(
                f"--encoder {spec!r}: no such file, and not one of {list(ENCODER_NAMES)} or "
                f"a URL.")
        stat = path.stat()  # read once per file version and run setting
        key = (spec, stat.st_mtime_ns, stat.st_size, self.task, self.reward_size,
               self.shadows, self.lite_render)
        return self._parsed("encoder_record", key, lambda: self._encoder_record(path))

    def _encoder_record(self, path: Path) -> dict[str, Any] | None:
        spec = self.encoder_spec
        from orca_torch.encoder_files import is_torchscript_file
        from orca_torch.fileio import load_torch_file
        from orca_torch.frame_cnn import is_trained_encoder_file

        if is_torchscript_file(path):
            return None
        payload = load_torch_file(path, "encoder file", "Give a trained encoder, resnet50 "
                                  "weights or a TorchScript file.")
        if not is_trained_encoder_file(payload):
            return None
        from orca_torch.training.encoder import check_encoder_fits

        meta = payload.get("meta") or {}
        check_encoder_fits(meta, task=self.task, size=self.reward_size, shadows=self.shadows,
                           lite_render=self.lite_render, where=f"--encoder {spec}")
        return meta

    @property
    def torch_threads(self) -> int | None:
        """``threads`` resolved: 1 on a CPU unless given (None: torch's default, on CUDA)."""
        if self.threads is not None:
            return self.threads
        return 1 if self.torch_device.type == "cpu" else None

    @property
    def torch_device(self) -> torch.device:
        """``device`` resolved (``auto``: CUDA when available, else the CPU): the one
        device every part of the run is built on."""
        return resolve_device(self.device)

    @property
    def pixel_agent(self) -> bool:
        """Whether the agent acts on frames (its class's ``uses_pixels``): its env renders."""
        from orca_torch.agents import agent_class

        return agent_class(self.agent).uses_pixels

    def agent_settings(self):
        """The agent's config as the run builds it: its defaults (``--fast``: the small SAC)
        with ``--agent-opt`` parsed and checked over them; the one place both are read."""
        from orca_torch.agents import agent_config

        def parse():
            options = parse_agent_options(self.agent, self.agent_options, fast=self.fast)
            return agent_config(self.agent, fast=self.fast, **options)

        # parsed once per value (the configs are frozen: every reader may share one)
        key = (self.agent, self.fast, repr(sorted(self.agent_options.items())))
        return self._parsed("agent_settings", key, parse)

    @property
    def run_dir(self) -> str:
        """``out``, or ``runs/TASK-REWARD-sSEED``."""
        if self.out:
            return self.out
        return f"runs/{self.task}-{self.reward_spec.tag}-s{self.seed}"

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """A config from saved fields; unknown fields (from another version) are an error."""
        names = {f.name for f in dataclasses.fields(cls)}
        data = {RENAMED_FIELDS.get(k, k): v for k, v in data.items()}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(
                f"the saved config has fields this version does not know: {unknown}; it was "
                f"written by another version of orca_torch."
            )
        return cls(**data)

    def validate(self, *, check_steps: bool = True) -> None:
        """Checks every value; raises ``ValueError`` naming the flag and what it expects.

        Args:
            check_steps: also :meth:`check_steps` and :meth:`check_episode_rule`, which
                read other fields (a resume checks its resolved config instead: fields it
                was not given come from the saved run).
        """
        from orca_torch.tasks import task_names

        if self.task not in task_names():
            raise ValueError(f"--task: unknown task {self.task!r}; expected one of "
                             f"{task_names()}.")
        if isinstance(self.reward, str) and any(ch.isspace() for ch in self.reward):
            raise ValueError(
                f"--reward has no spaces (it names the run's folder): write it like "
                f"'temporal_ot:500000,orca', got {self.reward!r}.")
        spec = self.reward_spec  # parses --reward and --scale (ValueError naming the flag)
        if self.out is not None and not (isinstance(self.out, str) and self.out.strip()):
            raise ValueError(f"--out must name the run's directory, got {self.out!r} (leave "
                             f"it out for runs/TASK-REWARD-sSEED).")
        for name in ("steps", "num_envs", "eval_every", "eval_episodes", "checkpoint_every",
                     "pixel_size", "num_demos"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{_flag(name)} must be an integer > 0, got {value!r}.")
        for name in ("seed", "demo_seed"):  # numpy's and Gymnasium's seed range
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not (
                    0 <= value <= MAX_SEED):
                raise ValueError(f"{_flag(name)} must be an integer >= 0 and below 2**32, got "
                                 f"{value!r}.")
        if self.num_envs > MAX_ENVS:
            raise ValueError(
                f"--num-envs {self.num_envs} would start {self.num_envs} env processes; at most "
                f"{MAX_ENVS} are supported (about one per CPU core is fastest: this machine has "
                f"{os.cpu_count()}).")
        if isinstance(self.context, bool) or not isinstance(self.context, int) or self.context < 1:
            raise ValueError(f"--context must be an integer >= 1, got {self.context!r}.")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise ValueError(f"--threads must be an integer >= 1, got {self.threads!r}.")
        resolve_device(self.device)  # an unknown or unavailable device: say which and why
        if isinstance(self.checkpoint_minutes, bool) or not (
            isinstance(self.checkpoint_minutes, (int, float))
            and math.isfinite(self.checkpoint_minutes) and self.checkpoint_minutes >= 0
        ):
            raise ValueError(f"--checkpoint-minutes must be a finite number >= 0 (0: checkpoint "
                             f"by --checkpoint-every only), got {self.checkpoint_minutes!r}.")
        for name in ("reward_limit", "max_abs_q"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{_flag(name)} must be a finite number > 0, got {value!r}.")
        if self.tau is not None and not (
            isinstance(self.tau, (int, float)) and math.isfinite(self.tau) and self.tau > 0
        ):
            raise ValueError(f"--tau must be a finite number > 0, got {self.tau!r}.")
        spec.check(tau=self.tau)
        if self.misaligned is not None:
            parse_misaligned(self.misaligned)
        from orca_torch.agents import AGENTS, agent_class

        if self.agent not in AGENTS:
            raise ValueError(f"--agent must be one of {', '.join(map(repr, AGENTS))}, got "
                             f"{self.agent!r}.")
        agent = agent_class(self.agent)
        if self.fast and agent.fast_config is None:
            raise ValueError(f"--fast is the small state-SAC setting; drop it with --agent "
                             f"{self.agent}.")
        self.agent_settings()  # parses --agent-opt
        if check_steps:
            self.check_steps()
        if spec.kind == "gaifo":
            if agent.n_step != 1:
                raise ValueError(
                    "--reward gaifo needs a one-step agent (--agent sac): its reward is "
                    "recomputed when a batch is sampled, which n-step returns cannot follow."
                )
            _ = self.gaifo  # parses --gaifo-opt
        elif self.gaifo_options:
            raise ValueError("--gaifo-opt is for --reward gaifo only.")
        if self.metric not in METRICS:
            raise ValueError(f"--metric: unknown metric {self.metric!r}; expected one of "
                             f"{list(METRICS)}.")
        self._check_reward_input(spec)
        if self.logger not in LOGGERS:
            raise ValueError(f"--logger must be one of {list(LOGGERS)}, got {self.logger!r}.")
        ends_on_fall(self.episode_end)
        if check_steps:
            self.check_episode_rule()
        if self.demos and self.num_demos != 1:
            raise ValueError("--num-demos collects demos; with --demo files, drop it.")
        for i, path in enumerate(self.demos):
            if not isinstance(path, str) or not path:
                raise ValueError(f"--demo {i}: expected a file path, got {path!r}.")


    def check_episode_rule(self) -> None:
        """``--episode-end`` against the task: a fall rule is for the Humanoid tasks."""
        from orca_torch.tasks import task_spec

        try:
            task_spec(self.task, ends_on_fall=ends_on_fall(self.episode_end))
        except ValueError as err:
            raise ValueError(f"--episode-end {self.episode_end}: {err}") from None

    def check_steps(self) -> None:
        """``--steps`` against the agent's random warm-up: a run that ends inside it would
        never update the agent (it trains nothing)."""
        warmup = self.agent_settings().random_steps
        if self.steps < warmup:
            raise ValueError(
                f"--steps {self.steps} ends inside the agent's random warm-up of {warmup} steps "
                f"(random actions, no update), so the run would train nothing: pass --steps "
                f"{warmup} or more, or shorten the warm-up with --agent-opt random_steps=N "
                f"(N <= {self.steps})."
            )


def _flag(name: str) -> str:
    f = next(f for f in dataclasses.fields(TrainConfig) if f.name == name)
    return f.metadata.get("flag", "--" + name.replace("_", "-"))


# ------------------------------------------------------------------------------ parsers
METRICS = ("auto", "euclidean", "sqeuclidean", "cosine")


def resolve_metric(metric: Any, reward_input: Any) -> str:
    """``--metric`` as the cost uses it: ``auto`` (or None, from a config saved before
    ``auto``) is euclidean on state features and cosine on frame features."""
    if metric in (None, "auto"):
        return "cosine" if reward_input == "pixels" else "euclidean"
    if metric not in METRICS:
        raise ValueError(f"--metric: unknown metric {metric!r}; expected one of {list(METRICS)}.")
    return metric


def resolve_device(text: Any) -> torch.device:
    """The ``torch.device`` of ``--device``: ``auto`` is CUDA when
    ``torch.cuda.is_available()``, else the CPU; ``cpu``, ``cuda`` and ``cuda:N`` are
    checked to exist here. Raises ``ValueError`` (naming the flag and the way out) for
    anything else."""
    import torch

    if not isinstance(text, str):
        raise ValueError(f"--device must be auto, cpu, cuda or cuda:N, got {text!r}.")
    name = text.strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    kind, sep, index = name.partition(":")
    if kind != "cuda" or (sep and not (index.isascii() and index.isdigit())):
        raise ValueError(f"--device: unknown device {text!r}; expected auto, cpu, cuda or "
                         f"cuda:N (N: a GPU index).")
    if not torch.cuda.is_available():
        raise ValueError(
            f"--device {text}: CUDA is not available on this machine (torch "
            f"{torch.__version__}, torch.cuda.is_available() is False); use --device auto "
            f"(CUDA when there is one, else the CPU) or --device cpu.")
    count = torch.cuda.device_count()
    if sep and int(index) >= count:
        raise ValueError(f"--device {text}: this machine has {count} CUDA device(s) "
                         f"(cuda:0 .. cuda:{count - 1}); use one of those, cuda or auto.")
    return torch.device(name)


def prepare_config(cfg: TrainConfig, *, resume: bool = False,
                   explicit: set[str] | None = None) -> TrainConfig:
    """The one place a run's config is checked and resolved, once per run: ``cfg``
    validated, with ``resume`` the saved run's config with the changes asked for
    (:func:`resolve_config`), its steps checked against the agent's warm-up, and ``device``
    resolved (``auto`` becomes what it means here: config.json and result.json record it;
    the device is not part of a run, so a resume may move it).

    Raises:
        ValueError: a bad setting, or one that contradicts the saved run (named).
        FileNotFoundError: ``resume`` without a saved run.
    """
    cfg.validate(check_steps=not resume)
    cfg = resolve_config(cfg, resume, explicit)
    if resume:
        cfg.check_steps()  # the resolved steps against the saved run's warm-up
        cfg.check_episode_rule()  # and the rule against its task
    return cfg.replace(device=str(cfg.torch_device))


def resolve_config(cfg: TrainConfig, resume: bool, explicit: set[str] | None = None
                   ) -> TrainConfig:
    """The config a run uses: ``cfg``, or with ``resume`` the saved one of ``cfg.run_dir``
    with the changes it allows (``steps``, ``progress_bar``, ``threads``, ``logger``).

    Args:
        explicit: the fields the user gave (CLI flags): those that contradict the saved run
            raise ``ValueError``, naming them. None: every field counts as given.
    """
    if not resume:
        return cfg
    from orca_torch.training.checkpoint import read_config_json  # (torch: not at CLI start)

    run_dir = Path(cfg.run_dir)
    saved_path = run_dir / "config.json"
    if not saved_path.exists():
        if (run_dir / "checkpoint.pt").exists():
            raise FileNotFoundError(
                f"--resume: the run in {run_dir} has a checkpoint.pt but no config.json, "
                f"which says what the run is: restore config.json from a copy of the run, "
                f"or start afresh there with --overwrite (drop --resume)."
            )
        raise FileNotFoundError(
            f"--resume: no run to resume in {run_dir} (no config.json): point --out at the "
            f"run's directory, or drop --resume to start a new run there."
        )
    saved = TrainConfig.from_dict(read_config_json(
        saved_path, TrainConfig, fix="Restore a good copy, or start the run afresh there "
        "with --overwrite (drop --resume).", renamed=RENAMED_FIELDS))
    names = {f.name for f in dataclasses.fields(TrainConfig)} - {"out"}
    given = names if explicit is None else (set(explicit) & names)
    old = dataclasses.asdict(saved)
    wanted = {**old, **{n: getattr(cfg, n) for n in given}}  # the saved run, as asked for
    if explicit is not None:  # options given again with the same values are fine
        for name in ("agent_options", "gaifo_options"):
            wanted[name] = {**old[name], **wanted[name]}
    clash = config_differences(old, wanted, given - RESUMABLE_CHANGES)
    if clash:
        what = ", ".join(f"{n}: saved {a!r}, given {b!r}" for n, (a, b) in clash.items())
        raise ValueError(
            f"--resume continues the run saved in {run_dir} with its own settings, but "
            f"different ones were given ({what}). Drop those flags to resume, or pass a new "
            f"--out to start another run."
        )
    changes = {n: getattr(cfg, n) for n in given & RESUMABLE_CHANGES}
    return saved.replace(out=cfg.out or saved.out, **changes)


def parse_misaligned(text: str, *, saved: bool = False) -> tuple[str, int]:
    """``"fast:2"`` -> ``("fast", 2)``.

    A speed without a level is refused (which level was meant?), except with ``saved``: a
    config saved by an earlier version, which read ``"fast"`` as level 1, still means that.
    """
    speed, sep, level = str(text).partition(":")
    if speed not in ("fast", "slow", "mixed"):
        raise ValueError(
            f"--misaligned must be SPEED:LEVEL with SPEED fast, slow or mixed, got {text!r}."
        )
    if not sep:
        if saved:
            return speed, 1
        raise ValueError(
            f"--misaligned {text} has no level: write SPEED:LEVEL with LEVEL 1-5 (1 the "
            f"mildest), e.g. --misaligned {speed}:2."
        )
    if not (level.isascii() and level.isdigit()) or not 1 <= int(level) <= 5:
        raise ValueError(f"--misaligned: LEVEL must be an integer 1-5, got {text!r}.")
    return speed, int(level)


def _coerce(value: Any, target: Any, where: str) -> Any:
    """``value`` (a JSON value or a string) as the field type ``target``."""
    base = target
    if isinstance(target, types.UnionType) or typing.get_origin(target) is typing.Union:
        args = [a for a in typing.get_args(target) if a is not type(None)]
        if value is None:
            return None
        base = args[0]
    if base is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
            return value.lower() in ("true", "1")
        raise ValueError(f"{where} must be true or false, got {value!r}.")
    if base is int:
        if isinstance(value, bool) or not (
            isinstance(value, int) or (isinstance(value, float) and value.is_integer())
        ):
            raise ValueError(f"{where} must be an integer, got {value!r}.")
        return int(value)
    if base is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where} must be a number, got {value!r}.")
        return float(value)
    if base is str:
        return str(value)
    return value


def _typed_options(cls: type, items: dict[str, Any], what: str, flag: str) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    out = {}
    for key, value in items.items():
        if key not in known:
            raise ValueError(
                f"{flag}: {what} has no option {key!r}; known options: {sorted(known)}."
            )
        out[key] = _coerce(value, hints[key], f"{flag} {key}")
    return out


def parse_agent_options(agent: str, items: dict[str, Any], *, fast: bool = False
                        ) -> dict[str, Any]:
    """Checks ``--agent-opt`` keys against the agent's config fields and types."""
    from orca_torch.agents import agent_config_class

    out = _typed_options(agent_config_class(agent), items, f"the {agent} agent",
                         "--agent-opt")
    for key in ("hidden", "depth", "batch_size", "update_every", "buffer_size", "n_step",
                "frame_stack", "channels", "feature_dim"):
        if key in out and out[key] < 1:
            raise ValueError(f"--agent-opt {key} must be >= 1, got {out[key]!r}.")
    for key in ("random_steps", "pad", "std_steps", "std_clip", "std_start", "std_end"):
        if key in out and out[key] < 0:
            raise ValueError(f"--agent-opt {key} must be >= 0, got {out[key]!r}.")
    for key in ("lr", "alpha_init"):
        if key in out and not (math.isfinite(out[key]) and out[key] > 0):
            raise ValueError(f"--agent-opt {key} must be a finite number > 0, got {out[key]!r}.")
    if "gamma" in out and not 0 <= out["gamma"] <= 1:
        raise ValueError(f"--agent-opt gamma must be in [0, 1], got {out['gamma']!r}.")
    if "target_tau" in out and not 0 < out["target_tau"] <= 1:
        raise ValueError(f"--agent-opt target_tau must be in (0, 1], got {out['target_tau']!r}.")
    return out


def same_setting(name: str, saved: dict[str, Any], wanted: dict[str, Any]) -> bool:
    """Whether field ``name`` of two configs (as dicts: a saved run's and the one asked for)
    gives the same run. ``scale`` compares as the rewards see it (the module scales of
    :class:`~orca_torch.rewards.spec.RewardSpec`, with the saved run's reward);
    ``agent_options`` / ``gaifo_options`` compare as the settings they give over their
    defaults (each config's own ``agent`` and ``fast``), so
    ``update_every=1`` for the fast SAC, whose default it is, is no option at all; options
    that no longer parse compare as given; ``misaligned`` compares as the speed and level it
    gives (an earlier version's saved ``"fast"`` is ``"fast:1"``). Every other field
    compares as it is."""
    # a field a saved config lacks (an earlier version) ran as its default does
    default = _FIELD_DEFAULTS.get(name)
    old, new = saved.get(name, default), wanted.get(name, default)
    if old == new:
        return True
    if name in ("reward_size", "encoder_weights", "encoder", "lite_render") and (
            name != "lite_render" or saved.get("agent", "sac") == "sac") and "pixels" not in (
            saved.get("reward_input", "state"), wanted.get("reward_input", "state")):
        return True  # the frame reward's settings do nothing for a state reward
    if name == "metric":  # as the cost sees it (auto: by each config's reward input)
        try:
            return (resolve_metric(old, saved.get("reward_input", "state"))
                    == resolve_metric(new, wanted.get("reward_input", "state")))
        except ValueError:
            return False
    if name == "episode_end":  # as each config's task takes it (Metaworld: always horizon)
        return _episode_rule(saved) == _episode_rule(wanted)
    if name == "misaligned" and old is not None and new is not None:
        try:  # a saved level-less "fast" is "fast:1"
            return parse_misaligned(old, saved=True) == parse_misaligned(new, saved=True)
        except ValueError:
            return False
    if name == "scale" and old is not None:  # as the rewards see it (the saved run's reward)
        reward = saved.get("reward", wanted.get("reward", ""))
        try:
            return (RewardSpec.parse(reward, old).module_scales
                    == RewardSpec.parse(reward, new).module_scales)
        except ValueError:  # a value that no longer parses (a saved config) is not the same
            return False
    if name not in ("agent_options", "gaifo_options"):
        return False
    from orca_torch.agents import agent_config

    try:
        if name == "gaifo_options":
            return GAIfOConfig(**(old or {})) == GAIfOConfig(**(new or {}))
        return (agent_config(saved.get("agent", "sac"), fast=bool(saved.get("fast")),
                             **(old or {}))
                == agent_config(wanted.get("agent", "sac"), fast=bool(wanted.get("fast")),
                                **(new or {})))
    except (TypeError, ValueError):
        return False


def ends_on_fall(episode_end: str) -> bool | None:
    """``--episode-end`` as the envs take it: True (a fall ends an episode), False (only the
    horizon does) or None (the task's rule); ``ValueError`` for another value."""
    if not isinstance(episode_end, str) or episode_end not in EPISODE_ENDS:
        raise ValueError(f"--episode-end must be one of {list(EPISODE_ENDS)}, got "
                         f"{episode_end!r}.")
    return EPISODE_ENDS[episode_end]


def _episode_rule(config: dict[str, Any]) -> Any:
    """Whether a fall ends a config's episodes (as a dict; None: nothing falls), or its
    text where it does not resolve."""
    from orca_torch.tasks import task_spec

    text = config.get("episode_end", "task")
    try:
        return task_spec(config.get("task", _FIELD_DEFAULTS.get("task")),
                         ends_on_fall=ends_on_fall(text)).ends_on_fall
    except (ValueError, TypeError):
        return ("unresolved", text)


def config_differences(saved: dict[str, Any], wanted: dict[str, Any],
                       names: Any = None) -> dict[str, tuple[Any, Any]]:
    """The fields in which two configs (as dicts) give different runs: ``{name: (saved,
    wanted)}`` by :func:`same_setting`, over ``names`` (default: every field but those of
    :data:`RUN_INDEPENDENT`). The one comparison behind ``--resume`` and a sweep's
    finished-run and started-run checks."""
    if names is None:
        names = [f.name for f in dataclasses.fields(TrainConfig)
                 if f.name not in RUN_INDEPENDENT]
    return {n: (saved.get(n), wanted.get(n)) for n in sorted(names)
            if not same_setting(n, saved, wanted)}


def parse_gaifo_options(items: dict[str, Any]) -> dict[str, Any]:
    """Checks ``--gaifo-opt`` keys against :class:`GAIfOConfig` fields and types."""
    from orca_torch.gaifo import GAIFO_REWARDS

    out = _typed_options(GAIfOConfig, items, "GAIfO", "--gaifo-opt")
    for key in ("hidden", "depth", "update_every"):
        if key in out and out[key] < 1:
            raise ValueError(f"--gaifo-opt {key} must be >= 1, got {out[key]!r}.")
    if "lr" in out and not (math.isfinite(out["lr"]) and out["lr"] > 0):
        raise ValueError(f"--gaifo-opt lr must be a finite number > 0, got {out['lr']!r}.")
    if "grad_penalty" in out and not (math.isfinite(out["grad_penalty"])
                                      and out["grad_penalty"] >= 0):
        raise ValueError(f"--gaifo-opt grad_penalty must be >= 0, got {out['grad_penalty']!r}.")
    if "reward" in out and out["reward"] not in GAIFO_REWARDS:
        raise ValueError(f"--gaifo-opt reward must be one of {sorted(GAIFO_REWARDS)}, got "
                         f"{out['reward']!r}.")
    return out


def key_value_arg(text: str) -> tuple[str, Any]:
    """argparse type of ``KEY=VALUE`` flags: the value parsed as JSON where it is JSON
    (``2``, ``1e-3``, ``true``), else kept as text."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


# ------------------------------------------------------------------------------ argparse
def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds one flag per field of :class:`TrainConfig` (help and defaults from it).

    Defaults are not stored in the namespace (``argparse.SUPPRESS``), so
    :func:`config_from_args` knows which flags were given.
    """
    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        meta = dict(f.metadata)
        flag = meta.pop("flag", "--" + f.name.replace("_", "-"))
        help_text = meta.pop("help", "")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        kind = hints[f.name]
        kwargs: dict[str, Any] = {"dest": f.name, "default": argparse.SUPPRESS}
        if kind is bool:
            kwargs["action"] = "store_false" if default else "store_true"
        elif typing.get_origin(kind) is list:
            kwargs.update(action="append", help=help_text)
        elif typing.get_origin(kind) is dict:
            kwargs.update(action="append", type=key_value_arg)
        else:
            base = kind
            if isinstance(kind, types.UnionType) or typing.get_origin(kind) is typing.Union:
                base = next(a for a in typing.get_args(kind) if a is not type(None))
            kwargs["type"] = base
        if "choices" in meta:
            kwargs["choices"] = meta.pop("choices")
        if "metavar" in meta:
            kwargs["metavar"] = meta.pop("metavar")
        shown = "" if kind is bool or default in (None, [], {}) else f" (default {default})"
        kwargs["help"] = help_text + shown
        parser.add_argument(flag, **kwargs)


def config_from_args(args: argparse.Namespace) -> tuple[TrainConfig, set[str]]:
    """The config of parsed ``args`` (over :class:`TrainConfig`'s defaults), and the names
    of the fields given on the command line."""
    given = {}
    for f in dataclasses.fields(TrainConfig):
        if not hasattr(args, f.name):
            continue
        value = getattr(args, f.name)
        if f.name in ("agent_options", "gaifo_options"):
            value = dict(value)
        given[f.name] = value
    return TrainConfig(**given), set(given)


# every field's default: what a config saved before the field existed ran with
_FIELD_DEFAULTS = {f.name: (f.default if f.default is not dataclasses.MISSING
                            else f.default_factory())
                   for f in dataclasses.fields(TrainConfig)}
# fields saved under an earlier name (read_config_json and from_dict map them): "progress"
# (the bar) was renamed so that it does not read as the reward scale "progress"
RENAMED_FIELDS = {"progress": "progress_bar"}
