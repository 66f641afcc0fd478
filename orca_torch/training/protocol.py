"""The reduced protocol: a CPU-sized version of the paper's Metaworld comparison.

State SAC (:data:`~orca_torch.agents.FAST_SAC`), Metaworld state features as the reward's
embedding, misaligned scripted-expert demos, rewards compared over tasks and seeds at a
fixed step budget. Each (task, reward, seed) is one run in ``OUT/<task>/<reward>/seed<k>``,
launched by :func:`~orca_torch.training.launch.launch` (a local process pool, or one Ray task
per run); each run writes ``result.json`` (its final evaluation and config) when it
completes, so a sweep can span several sittings: finished runs are skipped, unfinished ones
resume from their checkpoint. The report is built from the result files alone: per task
the mean and IQM of the final normalised return with 95% stratified-bootstrap CIs, the
aggregate IQM over tasks x seeds, learning curves and a performance profile
(:mod:`orca_torch.training.stats`).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from orca_torch.fileio import atomic_dir, check_name
from orca_torch.rewards.spec import DEFAULT_TARGET_RETURN, FIRST_EPISODE_SCALES, RewardSpec
from orca_torch.training.checkpoint import atomic_write_text, read_json
from orca_torch.training.config import (
    RESUMABLE_CHANGES,
    TrainConfig,
    config_differences,
)
from orca_torch.training.loop import train
from orca_torch.training.runlock import RunDirLocked

__all__ = [
    "export_results",
    "protocol_configs",
    "protocol_report",
    "read_result_tree",
    "read_results",
    "report_results",
    "run_one",
    "run_protocol",
    "tree_report",
]

DEFAULT_TASKS = ("door-close-v3", "button-press-v3")
# what a finished run's result.json must hold, and what to do about a damaged config.json
_RESULT_FIELDS = {"config": dict, "step": int, "norm_return": float, "success_rate": float}
_CONFIG_FIX = "Restore a good copy, or delete the run's directory to redo that run."
DEFAULT_REWARDS = ("orca", "temporal_ot")


def protocol_configs(
    out: str, *, tasks=DEFAULT_TASKS, rewards=DEFAULT_REWARDS, seeds=(0, 1),
    steps: int = 25_000, misaligned: str | None = "fast:2", eval_every: int = 5_000,
    eval_episodes: int = 10, scale: str = "auto", demos: int = 1,
    demo_files: tuple[str, ...] | list[str] = (),
    **overrides: Any,
) -> list[TrainConfig]:
    """One validated :class:`TrainConfig` per (task, reward, seed), in
    ``out/<task>/<reward>/seed<k>``; ``overrides`` set any other config field
    (``gaifo_options`` only that of the gaifo runs). ``demo_files`` (the runs' ``--demo``)
    and ``overrides["encoder"]`` may hold ``{task}``, replaced by each run's task (a demo
    video and an encoder per task)."""
    gaifo_options = overrides.pop("gaifo_options", None)
    if gaifo_options and not any(RewardSpec.parse(r).kind == "gaifo" for r in rewards):
        raise ValueError(f"--gaifo-opt is for gaifo runs, and the rewards are {list(rewards)}: "
                         f"add gaifo to --rewards or drop --gaifo-opt.")
    base = TrainConfig(agent="sac", fast=True, steps=steps, misaligned=misaligned,
                       eval_every=eval_every, eval_episodes=eval_episodes,
                       checkpoint_every=eval_every, threads=1, progress_bar=False, scale=scale,
                       num_demos=demos, **overrides)
    encoder = overrides.get("encoder")

    def per_task(text: str | None, task: str) -> str | None:
        return None if text is None else text.replace("{task}", task)

    configs = [replace(base, task=t, reward=r, seed=s,
                       out=str(Path(out) / t / RewardSpec.parse(r).tag / f"seed{s}"),
                       demos=[per_task(d, t) for d in demo_files],
                       encoder=per_task(encoder, t))
               for t in tasks for r in rewards for s in seeds]
    if gaifo_options:
        configs = [replace(c, gaifo_options=dict(gaifo_options))
                   if c.reward_spec.kind == "gaifo" else c for c in configs]
    for cfg in configs:
        cfg.validate()
    return configs


def _differences(saved: dict, cfg: TrainConfig) -> dict[str, tuple]:
    """The fields in which a saved run's config gives another run than ``cfg``."""
    return config_differences(saved, dataclasses.asdict(cfg))


def run_one(cfg: TrainConfig) -> dict:
    """One run of the sweep: skipped when its ``result.json`` exists (and was made with the
    same config: a different one is an error, not a silent reuse), resumed when it has a
    checkpoint, started afresh otherwise; a failure is written to ``error.txt`` and
    returned, not raised."""
    run_dir = Path(cfg.out)
    done = run_dir / "result.json"
    try:
        if done.exists():
            result = _load_result(done)
            diff = _differences(result.get("config", {}), cfg)
            if diff:
                what = ", ".join(f"{k}: {a!r} there, {b!r} asked" for k, (a, b) in diff.items())
                raise ValueError(
                    f"{done} was made with another config ({what}): use a new --out for the "
                    f"sweep, or delete that run to redo it."
                )
            (run_dir / "error.txt").unlink(missing_ok=True)  # an earlier refusal's
            return result
        resume = (run_dir / "checkpoint.pt").exists()
        # a run killed before its first checkpoint left nothing worth keeping
        result = train(cfg, resume=resume, overwrite=not resume)
    except RunDirLocked as err:  # another process trains it: leave its files alone
        return {"skipped": f"skipped: {err}"}
    except Exception as err:  # one failed run must not kill the sweep
        run_dir.mkdir(parents=True, exist_ok=True)
        message = f"{type(err).__name__}: {err}"
        atomic_write_text(run_dir / "error.txt", message + "\n")
        return {"error": message}
    (run_dir / "error.txt").unlink(missing_ok=True)
    return result


def run_protocol(configs: list[TrainConfig], out: str, *, launcher: str = "local",
                 jobs: int = 2, address: str | None = None) -> str:
    """Runs every config (``jobs`` at a time, or through Ray), then returns
    :func:`protocol_report`."""
    from orca_torch.training.launch import launch

    def report(res) -> None:
        cfg = res.job
        value = res.value or {}
        status = res.error or value.get("error") or value.get("skipped") or (
            f"norm {value.get('norm_return', math.nan):.2f}, "
            f"success {value.get('success_rate', math.nan):.2f}")
        print(f"[protocol] {cfg.task} {cfg.reward} seed {cfg.seed}: {status}", flush=True)

    launch(run_one, configs, launcher=launcher, jobs_at_once=jobs, address=address,
           on_result=report)
    return protocol_report(configs, out)


def _load_result(path: Path) -> dict:
    return read_json(path, "run result", fields=_RESULT_FIELDS, fix="Delete it to rerun that "
                     "run (a sweep resumes it from its checkpoint).")


def finished_result(cfg: TrainConfig) -> dict | None:
    """The ``result.json`` of ``cfg``'s run when it was made with ``cfg`` (None when the run
    is unfinished or was made with another config: it is not this sweep's result)."""
    path = Path(cfg.out) / "result.json"
    if not path.exists():
        return None
    result = _load_result(path)
    return None if _differences(result.get("config", {}), cfg) else result


#: the errors a run's own reward (or the values learnt from it) caused: a sanity check
#: stopped it, which is an outcome of the method, so the run counts with its last evaluation
METHOD_FAILURES = ("RewardSanityError",)


def stopped_result(run_dir: Path) -> dict | None:
    """The result a run stopped by a sanity check (:data:`METHOD_FAILURES`, its
    ``error.txt``) counts with: its last evaluation in ``log.csv`` (none yet: normalised
    return and success 0, at step 0), marked ``"stopped"`` with the error. None for a run
    without such an error, or one that finished."""
    from orca_torch.training.logs import read_log

    run_dir = Path(run_dir)
    error_path = run_dir / "error.txt"
    if (run_dir / "result.json").exists() or not error_path.exists():
        return None
    error = error_path.read_text().strip()
    if not error.startswith(METHOD_FAILURES):
        return None
    rows = ([r for r in read_log(run_dir / "log.csv")
             if all(r.get(k) not in (None, "") for k in ("norm_return", "success_rate"))]
            if (run_dir / "log.csv").exists() else [])
    last = rows[-1] if rows else {"step": 0, "norm_return": 0.0, "success_rate": 0.0}
    config = (read_json(run_dir / "config.json", "run config", fix=_CONFIG_FIX)
              if (run_dir / "config.json").exists() else {})
    return {"step": int(float(last["step"])), "norm_return": float(last["norm_return"]),
            "success_rate": float(last["success_rate"]), "stopped": error,
            "config": config}


def read_results(configs: list[TrainConfig]) -> dict[str, dict[str, dict[int, dict]]]:
    """``{reward: {task: {seed: result}}}`` of the runs finished with their config (see
    :func:`finished_result`), and of those a sanity check stopped (:func:`stopped_result`:
    they count with their last evaluation); each result's ``"_run_dir"`` is its run's
    directory."""
    out: dict[str, dict[str, dict[int, dict]]] = {}
    for cfg in configs:
        result = finished_result(cfg)
        if result is None:
            result = stopped_result(Path(cfg.out))
            if result is not None and _differences(result.get("config", {}), cfg):
                result = None
        if result is not None:
            result["_run_dir"] = Path(cfg.out)
            out.setdefault(cfg.reward, {}).setdefault(cfg.task, {})[cfg.seed] = result
    return out


# the folder of one run under <task>/<label>/: seed<k> (runs that differ by seed) or
# demo<k> (runs that differ by demo seed: a demo study, see export_results)
REPLICATES = ("seed", "demo")


def _replicate_dirs(root: Path, name: str) -> list[Path]:
    """The run dirs under ``root/<task>/<label>/`` that hold a file ``name``; raises when
    the tree mixes seed and demo folders (their statistics would mix two kinds of
    replicate)."""
    dirs = sorted({p.parent for p in root.glob(f"*/*/*/{name}") if p.parent.is_dir()
                   and not any(part.startswith(".") for part in p.relative_to(root).parts)})
    for d in dirs:
        unit = _replicate_unit(d)
        k = d.name[len(unit):] if unit else ""
        if not (k.isascii() and k.isdigit() and str(int(k)) == k):
            raise ValueError(
                f"{d} is not a run folder: under <task>/<label>/ a run's folder is seed<k> "
                f"or demo<k> (k a plain integer, e.g. seed3, demo1001). Move it out of "
                f"{root}, or rename it.")
    units = {_replicate_unit(d) for d in dirs}
    if len(units) > 1:
        raise ValueError(
            f"{root} mixes seed<k> and demo<k> run folders; a report treats the folders of "
            f"one task and label as replicates of one kind. Export a demo study "
            f"(--export-by demo) to its own directory.")
    return dirs


def _replicate_unit(run_dir: Path) -> str | None:
    """``"seed"`` or ``"demo"``: the kind of run folder ``run_dir`` is (None: neither)."""
    return next((u for u in REPLICATES if run_dir.name.startswith(u)), None)


def _export_target(dest: str | Path, cfg: TrainConfig, label: str | None, by: str) -> Path:
    k = cfg.seed if by == "seed" else cfg.demo_seed
    return Path(dest) / cfg.task / (label or cfg.reward_spec.tag) / f"{by}{k}"


def read_result_tree(root: str | Path) -> dict[str, dict[str, dict[int, dict]]]:
    """``{label: {task: {k: result}}}`` from ``root/<task>/<label>/seed<k>/result.json``
    (a sweep directory, or the small files :func:`export_results` copied), or from
    ``demo<k>/`` folders (a demo study: ``k`` is the demo seed); each result's
    ``"_run_dir"`` is its run's directory."""
    out: dict[str, dict[str, dict[int, dict]]] = {}
    for seed_dir in _replicate_dirs(Path(root), "result.json"):
        label, task = seed_dir.parent.name, seed_dir.parent.parent.name
        k = int(seed_dir.name[len(_replicate_unit(seed_dir)):])
        result = _load_result(seed_dir / "result.json")
        if not (seed_dir / "config.json").exists():  # every run and export writes it
            raise ValueError(
                f"{seed_dir} holds a result.json without its config.json: an incomplete "
                f"copy (an export killed midway by an earlier version?). Export the run "
                f"again (protocol --export), or remove the folder.")
        result["_run_dir"] = seed_dir
        out.setdefault(label, {}).setdefault(task, {})[k] = result
    for seed_dir in _replicate_dirs(Path(root), "error.txt"):  # a sanity check stopped it
        result = stopped_result(seed_dir)
        if result is not None:
            label, task = seed_dir.parent.name, seed_dir.parent.parent.name
            k = int(seed_dir.name[len(_replicate_unit(seed_dir)):])
            result["_run_dir"] = seed_dir
            out.setdefault(label, {}).setdefault(task, {})[k] = result
    # each task's runs in seed (or demo) order, a stopped run among the others: the bootstrap
    # resamples by position, so a CI must not depend on which runs stopped
    return {label: {task: dict(sorted(runs.items())) for task, runs in tasks.items()}
            for label, tasks in out.items()}


def export_results(configs: list[TrainConfig], dest: str | Path, *, label: str | None = None,
                   by: str = "seed") -> list[Path]:
    """Copies the small files of the finished runs (``result.json``, ``log.csv``,
    ``config.json``) to ``dest/<task>/<label>/seed<k>/`` (``label``: the reward's tag by
    default), e.g. to commit the evidence of a sweep without its checkpoints. With
    ``by="demo"`` the folder is ``demo<demo seed>/`` instead: a demo study, whose report
    takes the demos as its replicates (runs of one task and label that differ by demo, not
    by seed; two runs of one demo seed would land in one folder, so this raises). Runs that
    stopped with an error are copied too (``error.txt`` instead of ``result.json``), so
    that a report lists them rather than dropping them; runs finished with another config
    than ``configs`` say are not (they are not this sweep's). A run exported again replaces
    its earlier files (those the run no longer has are removed)."""
    if by not in REPLICATES:
        raise ValueError(f"by must be one of {REPLICATES}, got {by!r}")
    if label is not None:  # one folder name under <task>/, checked before any write
        check_name(label, "the export label (--export-label)")
    # one run per target folder: two runs of one folder would overwrite each other
    targets: dict[Path, TrainConfig] = {}
    demos_of: dict[tuple, list[TrainConfig]] = {}
    for cfg in configs:
        lab = label or cfg.reward_spec.tag
        target = _export_target(dest, cfg, label, by)
        if target in targets and Path(targets[target].out) != Path(cfg.out):
            raise ValueError(
                f"export: the runs {targets[target].out} and {cfg.out} would both go to "
                f"{target} (same task, label and {by}); "
                + ("a demo study exports one run per demo seed: export seeds with "
                   "--export-by seed" if by == "demo" else
                   "runs that differ by demo seed need --export-by demo, and two rewards "
                   "need two labels") + ".")
        targets[target] = cfg
        if by == "demo" and cfg.demos:
            raise ValueError(
                f"export by demo: {cfg.out} learns from demo files ({cfg.demos[0]}, ...), "
                f"not from collected demos, so its demo seed does not say which demo it saw. "
                f"Export it with --export-by seed.")
        if by == "demo":
            demos_of.setdefault((cfg.task, lab), []).append(cfg)
    for (task, lab), cfgs in demos_of.items():  # --num-demos n uses seeds k..k+n-1
        ranges = sorted((c.demo_seed, c.demo_seed + c.num_demos - 1) for c in cfgs)
        for (a0, a1), (b0, _) in zip(ranges, ranges[1:], strict=False):
            if b0 <= a1:
                raise ValueError(
                    f"export by demo: {task} / {lab} has runs whose demos overlap (demo "
                    f"seeds {a0}-{a1} and {b0}-...; a run of n demos, protocol --demos n, "
                    f"uses demo seeds k..k+n-1), so they are not independent demos. Space "
                    f"their --demo-seed by at least n.")
    names = ("result.json", "error.txt", "log.csv", "config.json")
    copied = []
    for cfg in configs:
        src = Path(cfg.out)
        inside = next((p for p in (Path(dest).resolve(), *Path(dest).resolve().parents)
                       if p == src.resolve()), None)
        if inside is not None and Path(dest).resolve() != src.resolve():
            raise ValueError(f"export: {dest} lies inside the run {src}; export to a folder "
                             f"outside the sweep's runs.")
        if (src / "result.json").exists():
            if finished_result(cfg) is None:
                continue
            keep = [n for n in names if n != "error.txt" and (src / n).exists()]
        elif (src / "error.txt").exists():
            keep = [n for n in names if (src / n).exists()]
        else:
            continue
        target = _export_target(dest, cfg, label, by)
        if target.resolve() == src.resolve():
            continue  # exported into the sweep itself: the files are there already
        _refuse_another_run(target, cfg)

        def fill(tmp: Path, src=src, keep=keep, target=target) -> None:
            if target.is_dir():  # what else is there stays (a user's notes, plots)
                for old in target.iterdir():
                    if old.name not in names:
                        (shutil.copytree if old.is_dir() else shutil.copy2)(old, tmp / old.name)
            for name in keep:
                shutil.copyfile(src / name, tmp / name)

        # the replicate's files land together or not at all (a killed export leaves the
        # folder as it was, never a result.json without its log)
        atomic_dir(target, fill, then="export again")
        copied.append(target)
    return copied


def _refuse_another_run(target: Path, cfg: TrainConfig) -> None:
    """Raises when ``target`` already holds another run's files (its config names another
    run directory): an export never replaces one run's evidence by another's."""
    saved = target / "config.json"
    if not saved.exists():
        return
    other = read_json(saved, "exported run config", fix=_CONFIG_FIX).get("out")
    if other is not None and Path(other) != Path(cfg.out):
        raise ValueError(
            f"export: {target} holds the run {other}, not {cfg.out}; exporting would "
            f"replace one run's files by another's. Export to another directory or "
            f"--export-label, or remove {target} if the old run is to go.")


LAST_EVALS = 3
# (key of a run's scores, the heading of its table)
METRICS = (
    ("norm_return", "Final normalised return"),
    ("success_rate", "Final success rate"),
    ("last_norm_return", f"Normalised return, mean of the last {LAST_EVALS} evaluations"),
    ("last_success_rate", f"Success rate, mean of the last {LAST_EVALS} evaluations"),
)
# the metrics whose probabilities of improvement are tabled
IMPROVEMENT_METRICS = ("norm_return", "success_rate")


def run_scores(result: dict, run_dir: Path | None) -> dict[str, float]:
    """A finished run's scores: its final normalised return and success rate (from
    ``result.json``), and their means over the last :data:`LAST_EVALS` evaluations of its
    ``log.csv`` (left out when the log is missing or has fewer evaluations)."""
    from orca_torch.training.logs import read_log

    out = {"norm_return": float(result["norm_return"]),
           "success_rate": float(result["success_rate"])}
    log_path = None if run_dir is None else Path(run_dir) / "log.csv"
    if log_path is not None and log_path.exists():
        rows = [r for r in read_log(log_path)
                if all(r.get(k) not in (None, "") for k in ("norm_return", "success_rate"))]
        if len(rows) >= LAST_EVALS:
            last = rows[-LAST_EVALS:]
            for key in ("norm_return", "success_rate"):
                out[f"last_{key}"] = float(np.mean([float(r[key]) for r in last]))
    return out


def _cell(x: list[float], mean, iqm_) -> str:
    return (f"{mean.value:.2f} [{mean.low:.2f}, {mean.high:.2f}] · IQM {iqm_.value:.2f} "
            f"[{iqm_.low:.2f}, {iqm_.high:.2f}] ({len(x)})")


def _metric_table(key: str, title: str, scores: dict, tasks: list[str], labels: list[str],
                  common: list[str]) -> list[str]:
    """One metric's markdown table: per task and label the mean and the IQM over seeds
    with CIs, then the aggregate over the tasks every label has."""
    from orca_torch.training.stats import aggregate_intervals, task_intervals

    have = {r: {t: x for t, x in scores[r].items() if x} for r in labels}
    have = {r: s for r, s in have.items() if s}
    if not have:
        return []
    lines = [f"**{title}**", "", "| task | " + " | ".join(labels) + " |",
             "|---|" + "---|" * len(labels)]
    per_task = {r: task_intervals({r: s}, metrics=("mean", "iqm"))[r] for r, s in have.items()}
    for t in tasks:
        row = [t]
        for r in labels:
            iv = per_task.get(r, {}).get(t)
            row.append("-" if iv is None else _cell(have[r][t], iv["mean"], iv["iqm"]))
        lines.append("| " + " | ".join(row) + " |")
    shared = [t for t in common if all(t in have.get(r, {}) for r in labels)]
    if shared and len(have) == len(labels):
        agg = aggregate_intervals({r: {t: have[r][t] for t in shared} for r in labels},
                                  metrics=("mean", "iqm"))
        what = ("all tasks" if len(shared) == len(tasks)
                else f"tasks every label has ({', '.join(shared)})")
        lines.append(f"| **{what}** | " + " | ".join(
            _cell([x for t in shared for x in have[r][t]], agg[r]["mean"], agg[r]["iqm"])
            for r in labels) + " |")
    return lines + [""]


def _pairwise_improvement(scores: dict[str, dict[str, list[float]]], tasks: list[str],
                          labels: list[str], common: list[str], title: str) -> list[str]:
    """Where two labels share more tasks than every label does (a sweep in progress, or a
    task run for some labels only), their probability of improvement over all the tasks
    both have, with the number of tasks in each cell; nothing when no pair has more."""
    from orca_torch.training.stats import probability_of_improvement

    def shared(a: str, b: str) -> list[str]:
        return [t for t in tasks if scores[a][t] and scores[b][t]]

    if not any(len(shared(a, b)) > len(common) for a in labels for b in labels if a != b):
        return []
    lines = [f"**Probability of improvement, {title}, over the tasks both labels have** "
             "(the number of tasks in brackets; the table above uses only the tasks every "
             "label has).", "", "| P(row > column) | " + " | ".join(labels) + " |",
             "|---|" + "---|" * len(labels)]
    for a in labels:
        cells = []
        for b in labels:
            both = shared(a, b) if a != b else []
            if not both:
                cells.append("-")
                continue
            iv = probability_of_improvement(
                {a: {t: scores[a][t] for t in both}, b: {t: scores[b][t] for t in both}}, a, b)
            cells.append(f"{iv.value:.2f} [{iv.low:.2f}, {iv.high:.2f}] ({len(both)})")
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    return lines + [""]


def _tables(by_metric: dict, tasks: list[str], labels: list[str], common: list[str]
            ) -> list[str]:
    """Every metric's table over ``tasks`` and the probabilities of improvement over the
    ``common`` ones (those every label has)."""
    from orca_torch.training.stats import improvement_table

    lines = []
    for key, title in METRICS:
        lines += _metric_table(key, title, by_metric[key], tasks, labels, common)
    if len(labels) > 1 and common:
        for key in IMPROVEMENT_METRICS:
            title = dict(METRICS)[key].lower()
            lines += [f"**Probability of improvement, {title}** over {', '.join(common)}: "
                      "P(a run of the row's label scores above one of the column's on the "
                      "same task), ties a half; above 0.5 with a CI clear of it: the row is "
                      "better.", "",
                      improvement_table({r: {t: by_metric[key][r][t] for t in common}
                                         for r in labels}), ""]
            lines += _pairwise_improvement(by_metric[key], tasks, labels, common, title)
    return lines


#: a report tree's record of the tasks a method, scale or setting was chosen on
ROLES_FILE = "roles.json"


def read_roles(root: str | Path) -> list[str] | None:
    """The tuning tasks recorded in ``root/roles.json`` (``{"tuned_on": [...], "why":
    "..."}``), or None when the tree has none."""
    path = Path(root) / ROLES_FILE
    if not path.exists():
        return None
    data = read_json(path, "task roles", fields={"tuned_on": list},
                     fix='Write it as {"tuned_on": ["TASK", ...], "why": "..."}.')
    return [str(t) for t in data["tuned_on"]]


def report_results(results: dict[str, dict[str, dict[int, dict]]], out: str | Path, *,
                   tasks: list[str] | None = None, labels: list[str] | None = None,
                   run_dirs: list[Path] | None = None, plots: bool = True,
                   configs: list[TrainConfig] | None = None, unit: str = "seed",
                   tuned_on: list[str] | None = None) -> str:
    """The markdown report of ``{label: {task: {seed: result}}}``, written to
    ``out/table.md`` (with ``profile.png`` and, from ``run_dirs`` with a ``log.csv``,
    ``curves.png`` when ``plots``). With ``configs`` (the sweep's), a run dir whose result
    was made with another config is listed as not counted and left out of the curves.

    For each metric of :data:`METRICS` (final normalised return and success rate, and
    their means over the last three evaluations), per task and label: the mean and the
    IQM over seeds, each with its 95% stratified-bootstrap CI, and the number of seeds;
    then both over tasks x seeds. Then the probability of improvement of every label over
    every other (Agarwal et al. 2021) on the final normalised return and success rate, with
    CIs; then one row per run. A result's ``run_dir`` (set by the readers) points at its
    ``log.csv`` for the last evaluations. ``unit``: what the runs of a task and label
    differ by, ``"seed"`` or ``"demo"`` (a demo study), as the text says. ``tuned_on``: the
    tasks a method, scale or setting was chosen on; every table is then given again over
    the held-out tasks (first) and over the tuning tasks, beside the pooled one. A run a
    sanity check stopped (``"stopped"`` in its result) counts with its last evaluation,
    as the text says.
    """
    if unit not in REPLICATES:
        raise ValueError(f"unit must be one of {REPLICATES}, got {unit!r}")
    from orca_torch.training.stats import performance_profile, plot_performance_profile

    run_dirs = [Path(d) for d in run_dirs or []]
    other = _other_configs(run_dirs, configs)
    if not any(results.values()):
        made = sum(how == "made" for how, _ in other.values())
        head = (f"no finished runs made with this sweep's config ({made} result.json made "
                f"with another, listed below)" if made else
                "no finished runs yet (no result.json under " + str(out) + ")")
        return "\n".join([head, *_per_run_table(run_dirs, other, unit)])
    labels = labels or list(results)
    tasks = tasks or list(dict.fromkeys(t for r in results.values() for t in r))
    done = {r: {t: results.get(r, {}).get(t, {}) for t in tasks} for r in labels}
    per_run = {r: {t: [run_scores(v, v.get("_run_dir")) for v in done[r][t].values()]
                   for t in tasks} for r in labels}
    labels = [r for r in labels if any(per_run[r].values())]
    # per task, each label on its own; aggregates and profiles over the tasks every label
    # has (a sweep in progress may not have them all yet)
    common = [t for t in tasks if all(per_run[r][t] for r in labels)]
    by_metric = {key: {r: {t: [x[key] for x in per_run[r][t] if key in x] for t in tasks}
                       for r in labels} for key, _ in METRICS}
    steps = sorted({int(v["step"]) for r in labels for t in tasks for v in done[r][t].values()
                    if "stopped" not in v})
    stopped = [(r, t) for r in labels for t in tasks for v in done[r][t].values()
               if "stopped" in v]
    lines = [
        f"Over {unit}s: mean [95% CI] · IQM [95% CI] ({unit}s), stratified bootstrap "
        "(Agarwal et al. 2021); over tasks: the mean of the task means (each task weighs "
        "the same) and the IQM of all runs. Normalised return: cumulative success over the "
        "scripted expert's on the same scenes (finishing sooner scores higher; above 1: "
        "sooner than the expert). Success rate: the fraction of evaluation episodes that succeed. "
        + (f"Runs of {steps[0]} steps." if len(steps) == 1 else
           f"Runs of different lengths ({', '.join(map(str, steps))} steps): compare with "
           "care." if steps else "")
        + (f" {len(stopped)} run{'s' if len(stopped) > 1 else ''} stopped by a sanity check "
           f"({', '.join(f'{r} on {t}' for r, t in stopped)}) "
           + ("count with their last evaluations" if len(stopped) > 1 else
              "counts with its last evaluation")
           + " (0 before the first): a run its reward made fail is an outcome of the method."
           if stopped else ""),
        "",
    ]
    held = [t for t in tasks if t not in (tuned_on or ())]
    tuning = [t for t in tasks if t in (tuned_on or ())]
    if tuned_on and held and tuning:
        lines += [f"Tasks by role: held out (nothing was chosen on them): {', '.join(held)}; "
                  f"tuning (a method, scale or setting was chosen on them): "
                  f"{', '.join(tuning)}. The pooled tables come first, then each group.", ""]
    lines += _tables(by_metric, tasks, labels, common)
    if tuned_on and held and tuning:
        for name, subset in (("Held-out tasks", held), ("Tuning tasks", tuning)):
            lines += [f"### {name}: {', '.join(subset)}", ""]
            lines += _tables(by_metric, subset, labels, [t for t in common if t in subset])
    lines += _per_run_table(run_dirs, other, unit)
    text = "\n".join(lines).rstrip("\n")
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "table.md", text + "\n")
    if plots:
        try:
            if common:
                shared = {r: {t: by_metric["norm_return"][r][t] for t in common}
                          for r in labels}
                plot_performance_profile(
                    performance_profile(shared), out_dir / "profile.png",
                    title="performance profile (final normalised return)"
                    + ("" if len(common) == len(tasks) else f", {len(common)} shared tasks"))
            from orca_torch.training.curves import plot_curves

            runs = [d for d in run_dirs if (d / "log.csv").exists()
                    and (d / "config.json").exists() and d not in other]
            # curves of finished runs (one stopped early would cut its group's mean short)
            runs = [d for d in runs if (d / "result.json").exists()] or runs
            if runs:
                plot_curves(runs, out_dir / "curves.png",
                            labels={Path(d): Path(d).parent.name for d in runs})
        except ImportError as err:  # matplotlib (the 'plot' extra) missing: the table stands
            import warnings

            from orca_torch.errors import missing_extra

            warnings.warn(f"report plots skipped: {missing_extra(err) or err}", stacklevel=2)
    return text


def _other_configs(run_dirs: list[Path], configs: list[TrainConfig] | None
                   ) -> dict[Path, tuple[str, list[str]]]:
    """The run dirs whose run differs from the sweep's config for that dir: ``("made",
    fields)`` for a result made with another config, ``("started", fields)`` for an
    unfinished run started with one. Dirs that agree, hold no config or are not the
    sweep's (``configs`` None: not known) are left out."""
    wanted = {Path(c.out).resolve(): c for c in configs or []}
    out = {}
    for d in run_dirs:
        cfg = wanted.get(d.resolve())
        if cfg is None:
            continue
        if (d / "result.json").exists():
            how, saved = "made", _load_result(d / "result.json").get("config", {})
        elif (d / "config.json").exists():
            how, saved = "started", read_json(d / "config.json", "run config", fix=_CONFIG_FIX)
        else:
            continue
        diff = set(_differences(saved, cfg))
        if how == "started":
            diff -= RESUMABLE_CHANGES  # a resume may change --steps
        if diff:
            out[d] = (how, sorted(diff))
    return out


def _per_run_table(run_dirs: list[Path],
                   other: dict[Path, tuple[str, list[str]]], unit: str = "seed") -> list[str]:
    rows = _per_run_rows(run_dirs, other)
    if not rows:
        return []
    return ["", "Per run: the final normalised return (or why there is none) and success "
            f"rate, their means over the last {LAST_EVALS} evaluations, the largest |Q| of "
            "the critic on any sampled batch during training, and the largest mean training "
            "return (10 episodes) over the first episode's, where a first-episode factor "
            "fixed it (how far rewards grew).", "",
            f"| task | label | {unit} | final norm | final success | last "
            f"{LAST_EVALS}: norm / success | max \\|Q\\| over the run | "
            "largest \\|training return\\| / first episode's |",
            "|---|---|---|---|---|---|---|---|", *rows]


def _per_run_rows(run_dirs: list[Path], other: dict[Path, tuple[str, list[str]]]
                  ) -> list[str]:
    """One markdown row per run directory with a ``log.csv`` or an ``error.txt`` (see
    :func:`report_results`): its final return, or why it stopped or is not counted
    (``other``: :func:`_other_configs`)."""
    from orca_torch.training.logs import read_log

    rows = []
    for d in run_dirs:
        log = read_log(d / "log.csv") if (d / "log.csv").exists() else []
        error = ((d / "error.txt").read_text().strip() if (d / "error.txt").exists()
                 else None)
        if not log and error is None:
            continue
        q, train = ([float(r[k]) for r in log if r.get(k) not in (None, "")]
                    for k in ("q_abs_max", "train_reward"))
        growth = "-"
        if train and (d / "config.json").exists():
            cfg = read_json(d / "config.json", "run config", fix=_CONFIG_FIX)
            try:
                scales = RewardSpec.of_saved(cfg).module_scales
            except ValueError:
                scales = ()
            if scales and all(sc in FIRST_EPISODE_SCALES for sc in scales):
                growth = f"{max(abs(v) for v in train) / DEFAULT_TARGET_RETURN:.3g}x"
        last = (f"after step {int(float(log[-1]['step']))}; last "
                f"{float(log[-1]['norm_return']):.2f}" if log else "before its first evaluation")
        how, fields = other.get(d, ("", []))
        success = last_k = "-"
        if how == "made":
            final = (f"not counted (made with another {', '.join(fields)}; its final "
                     f"{_load_result(d / 'result.json')['norm_return']:.2f})")
        elif how == "started":
            final = f"not counted (started with another {', '.join(fields)}; {last})"
        elif (d / "result.json").exists() and error is None:
            sc = run_scores(_load_result(d / "result.json"), d)
            final = f"{sc['norm_return']:.2f}"
            success = f"{sc['success_rate']:.2f}"
            if "last_norm_return" in sc:
                last_k = f"{sc['last_norm_return']:.2f} / {sc['last_success_rate']:.2f}"
        elif (d / "result.json").exists():
            final = f"not counted ({error[:80]})"
        elif error is not None and stopped_result(d) is not None:
            sc = stopped_result(d)
            final = (f"{sc['norm_return']:.2f}, counted: stopped ({error.split(':')[0]}) "
                     + (f"after step {int(float(log[-1]['step']))}, its last evaluation"
                        if log else "before its first evaluation, as 0"))
            success = f"{sc['success_rate']:.2f}"
        elif error is not None:
            final = f"stopped ({error.split(':')[0]}) {last}; not counted (not a sanity check)"
        else:
            final = f"unfinished ({last})"
        k = d.name[len(_replicate_unit(d)):] if d.name.startswith(REPLICATES) else d.name
        rows.append(f"| {d.parent.parent.name} | {d.parent.name} | {k} | "
                    f"{final} | {success} | {last_k} | {max(q) if q else math.nan:.3g} | "
                    f"{growth} |")
    return rows


def protocol_report(configs: list[TrainConfig], out: str, *, plots: bool = True) -> str:
    """:func:`report_results` of the finished runs of ``configs`` (from their result files
    alone), in ``out``."""
    return report_results(
        {RewardSpec.parse(r).tag: v for r, v in read_results(configs).items()}, out,
        tasks=list(dict.fromkeys(c.task for c in configs)),
        labels=list(dict.fromkeys(c.reward_spec.tag for c in configs)),
        run_dirs=[Path(c.out) for c in configs], plots=plots, configs=configs,
    )


def tree_report(root: str | Path, *, plots: bool = True, tuned_on: list[str] | None = None
                ) -> str:
    """:func:`report_results` of every result under ``root/<task>/<label>/seed<k>/`` (or
    ``demo<k>/``: a demo study), the tasks split by role by ``tuned_on`` (default: the
    tree's ``roles.json``, :func:`read_roles`)."""
    root = Path(root)
    units = {_replicate_unit(d) for d in _replicate_dirs(root, "*")}  # raises on both kinds
    run_dirs = sorted({d for name in ("log.csv", "error.txt")
                       for d in _replicate_dirs(root, name)})
    return report_results(read_result_tree(root), root, run_dirs=run_dirs, plots=plots,
                          unit=units.pop() if units else "seed",
                          tuned_on=read_roles(root) if tuned_on is None else tuned_on)
