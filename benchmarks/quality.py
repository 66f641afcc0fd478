"""Reward quality: the paper's failure modes, measured for every reward method.

    python benchmarks/quality.py                    # 4 tasks, a few minutes of CPU
    python benchmarks/quality.py --tasks button-press-v3 --learner-seeds 1 --quick

On Metaworld scripted-expert trajectories with state features
(:func:`orca_torch.tasks.metaworld_reward_features`, Euclidean cost), every method scores a
set of learner trajectories against one demo. Each trial is (task, demo variant, learner
seed); its candidate trajectories all have the task's horizon H and are built from real
rollouts:

* ``full``: the learner-seed expert rollout up to its first success, then holding that
  state until H. Progress 1.
* ``order`` (a): the rollout cut into k equal segments, replayed in a random non-identity
  order, then held.
* ``coverage`` (b): the rollout stopped after k' < k segments and held there.
* ``speed`` (c): the rollout at other speeds (every 2nd / 3rd frame; every frame repeated
  2 / 3 times, cut at H) or with a pause of 30 steps half-way.
* ``random`` (d): a uniformly random policy in the learner's scene. Progress 0.

Demo variants: the expert demo (another seed than every learner), and its misaligned copies
from :func:`orca_torch.tasks.misalign` (``fast``, ``slow``, ``mixed`` at level 2, misalign
seed 1: sections 1, 3 and 4 of 5 changed; ``mixed`` slows 1 and 3 and speeds up 4) and
:func:`orca_torch.tasks.pause` (a pause of N/2 frames half-way) -- (c) again, from the
demo's side.

Subgoals are k equal segments (k = 5) of the expert's path to its first success (the demo
itself, cut the same way, also holds its success for 10% of the horizon, as collected; that
hold is left out of the learner's segments, else "stopped after 4 of 5" would already have
succeeded). The true progress of a trajectory is the fraction
of subgoals completed in order: walking the segments 0, 1, ... a segment counts once the
trajectory, after completing the previous one, shows a frame from the second half of that
segment (not just its last frame, so that a copy sped up 2-3x, which skips frames, still
completes it).

Reported per method: how often the ``full`` trajectory gets a strictly higher summed reward
than every trajectory of a failure mode (a, b, d over all demo variants; "(c) demo" with the
misaligned demos against every negative; "(c) learner" how often each complete ``speed``
variant beats every negative, with the aligned demo), and the Spearman rank correlation of
summed reward with progress over all candidates of a trial, averaged over trials.

Two more columns measure the *magnitudes* a training run would see (issue 14):

* growth: ``|return of full| / |return of a random-policy rollout|``, the median over
  trials and random rollouts. Under the paper's scale (the first, random, episode's
  return fixed to 10) this is how far rewards can grow by the time the learner completes
  the demo in order (below 1: they shrink, as for the negative-cost baselines).
* spread: ``max / min`` of the returns of a trial's random rollouts (median over trials):
  how much the first-episode factor depends on which random episode came first.

ORCA's temperature comes from the cost scale: ``tau`` = the median Euclidean distance
between two frames of the demo (its self-cost matrix), so that ``P = exp(-C / tau)`` is
``1/e`` for a typical mismatch and near 1 for a match. Rows ``orca (tau=1)`` and
``orca (bounded)`` (the per-subgoal geometric mean ``exp(log r_t / N)``, same ``tau``) are
given beside it, with ``orca (tau=10)`` (training's temperature on these features) and
``orca (calibrated)`` / ``orca (progress)`` (``ORCAReward(scale=...)``: ORCA at a
temperature set by the demo's own costs, so ``tau`` cancels, the latter sharper and with an
in-order progress term; their first-episode factor is one constant per trial and changes
no ranking). Every other method uses the registry's defaults (the paper's), Threshold
included (``tau = 1``; with state costs across scenes its ``P > 0.9`` is never reached at
the first subgoal for any ``tau`` in 0.1..3, so it never advances).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script: make `orca_torch` and `benchmarks` importable
    sys.path.insert(0, str(ROOT))

DEFAULT_TASKS = ("button-press-v3", "door-open-v3", "window-open-v3", "push-v3")
SEGMENTS = 5
MODES = ("order", "coverage", "random")
RESULTS = ROOT / "benchmarks" / "results"
CACHE = ROOT / "runs" / "quality_cache"


# ------------------------------------------------------------------------ pure helpers
def segment_bounds(length: int, k: int) -> np.ndarray:
    """``k + 1`` boundaries of ``k`` equal segments of ``0..length-1`` (sizes differ by <= 1)."""
    if k < 1 or length < k:
        raise ValueError(f"need 1 <= k <= length, got k={k}, length={length}")
    return np.linspace(0, length, k + 1).round().astype(int)


def hold_to(index: np.ndarray, horizon: int) -> np.ndarray:
    """``index`` cut at ``horizon`` or padded by repeating its last entry (holding still)."""
    index = np.asarray(index, dtype=np.int64)
    if len(index) >= horizon:
        return index[:horizon].copy()
    return np.concatenate([index, np.full(horizon - len(index), index[-1])])


def progress(index: np.ndarray, bounds: np.ndarray) -> float:
    """Fraction of segments completed in order by a trajectory showing source frames ``index``.

    Segment ``i`` (frames ``bounds[i]..bounds[i+1]-1``) is completed at the first step after
    segment ``i-1``'s completion that shows a frame from its second half.
    """
    k = len(bounds) - 1
    t, done = 0, 0
    index = np.asarray(index)
    for i in range(k):
        lo, hi = int(bounds[i]), int(bounds[i + 1])
        width = max(1, math.ceil((hi - lo) / 2))
        hits = np.nonzero((index[t:] >= hi - width) & (index[t:] < hi))[0]
        if len(hits) == 0:
            break
        t += int(hits[0]) + 1
        done += 1
    return done / k


def rankdata(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n, ties sharing their average rank (as scipy.stats.rankdata)."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x))
    sx = x[order]
    i = 0
    while i < len(x):
        j = i
        while j + 1 < len(x) and sx[j + 1] == sx[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2 + 1
        i = j + 1
    return ranks


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation (Pearson on average ranks); NaN when either is constant."""
    rx, ry = rankdata(x), rankdata(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = math.sqrt(float((rx * rx).sum() * (ry * ry).sum()))
    return float((rx * ry).sum() / den) if den > 0 else math.nan


def beats_all(score: float, others: np.ndarray) -> bool:
    """``score`` strictly above every entry of ``others`` (ties are failures)."""
    return bool(len(others) == 0 or score > np.max(others))


def speed_index(length: int, factor: float) -> np.ndarray:
    """Source frames of a rollout played ``factor`` times faster (< 1: slower).

    Faster keeps every ``factor``-th frame and the last one; slower repeats each frame
    ``round(1 / factor)`` times.
    """
    if factor >= 1:
        idx = np.arange(0, length, int(round(factor)))
        return idx if idx[-1] == length - 1 else np.append(idx, length - 1)
    return np.repeat(np.arange(length), int(round(1 / factor)))


def pause_index(length: int, at: int, extra: int) -> np.ndarray:
    """Frame ``at`` shown ``extra`` more times."""
    return np.concatenate([np.arange(at + 1), np.full(extra, at), np.arange(at + 1, length)])


def permuted_index(bounds: np.ndarray, perm: list[int]) -> np.ndarray:
    """The segments replayed in the order ``perm``."""
    return np.concatenate([np.arange(bounds[s], bounds[s + 1]) for s in perm])


# ------------------------------------------------------------------------ trajectories
@dataclass
class Candidate:
    kind: str  # full | order | coverage | speed | random
    label: str
    progress: float
    features: torch.Tensor  # (H, F)


@dataclass
class Trial:
    task: str
    demo_variant: str
    learner_seed: int
    demo: torch.Tensor  # (N, F)
    candidates: list[Candidate] = field(default_factory=list)


def _expert_states(task: str, seed: int) -> torch.Tensor:
    """The expert's states up to its first success, and the success flags, as collected."""
    from orca_torch.tasks import collect_demo

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        demo = collect_demo(task, seed=seed, pixels=False)
    return demo.get("state"), demo.get("success")


def first_success(success: torch.Tensor) -> int:
    """Frames up to and including the first successful one (all of them if none)."""
    hits = torch.nonzero(success.reshape(-1))
    return int(hits[0, 0]) + 1 if len(hits) else int(success.numel())


def _random_states(task: str, seed: int, horizon: int) -> torch.Tensor:
    from orca_torch.tasks.metaworld import make_gym_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = make_gym_env(task, pixels=False, seed=seed, time_feature=False)
        rng = np.random.default_rng(seed)
        try:
            obs, _ = env.reset(seed=seed)
            states = [obs["observation"]]
            for _ in range(horizon):
                action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
                obs, _, terminated, truncated, _ = env.step(action)
                states.append(obs["observation"])
                if terminated or truncated:
                    break
        finally:
            env.close()
    return torch.from_numpy(np.stack(states)).float()


def rollouts(task: str, demo_seed: int, learner_seeds: list[int], randoms: int,
             cache: Path | None = CACHE) -> dict:
    """States of the demo, the learner-seed experts and the random-policy rollouts (cached)."""
    name = f"v2_{task}_d{demo_seed}_l{'-'.join(map(str, learner_seeds))}_r{randoms}.pt"
    path = cache / name if cache is not None else None
    if path is not None and path.exists():
        return torch.load(path, weights_only=True)
    from orca_torch.tasks.metaworld import get_task

    horizon = get_task(task).horizon
    data = {
        "demo": _expert_states(task, demo_seed),
        "experts": {s: _expert_states(task, s) for s in learner_seeds},
        "random": {
            s: [_random_states(task, 1000 * s + r, horizon) for r in range(randoms)]
            for s in learner_seeds
        },
        "horizon": horizon,
    }
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(data, path)
    return data


def demo_variants(demo_states: torch.Tensor, seed: int) -> dict[str, np.ndarray]:
    """Source-frame index maps of the aligned demo and its misaligned copies."""
    from orca_torch.tasks import make_demo, misalign, pause

    n = demo_states.shape[0]
    demo = make_demo(demo_states, success=torch.zeros(n, dtype=torch.bool))
    out = {"aligned": np.arange(n)}
    for speed in ("fast", "slow", "mixed"):
        d = misalign(demo, speed=speed, level=2, seed=seed, trim=False)
        out[speed] = d.get("index").numpy()
    out["paused"] = pause(demo, at=n // 2, length=n // 2).get("index").numpy()
    return out


def build_trials(task: str, data: dict, *, k: int = SEGMENTS, perms: int = 4,
                 seed: int = 0, misalign_seed: int = 1) -> list[Trial]:
    """Every (demo variant, learner seed) trial of one task, with its candidates."""
    from orca_torch.tasks import metaworld_feature_scale, metaworld_reward_features

    H = int(data["horizon"])
    demo_states = data["demo"][0]
    scale = metaworld_feature_scale(demo_states)
    demo_feat = metaworld_reward_features(demo_states, scale=scale).double()
    trials = []
    for variant, didx in demo_variants(demo_states, misalign_seed).items():
        for s, (states, success) in data["experts"].items():
            rng = np.random.default_rng(1000 * seed + int(s))
            states = states[: first_success(success)]
            feats = metaworld_reward_features(states, scale=scale).double()  # (M, F)
            M = feats.shape[0]
            bounds = segment_bounds(M, k)

            def cand(kind: str, label: str, index: np.ndarray, bounds=bounds,
                     feats=feats) -> Candidate:
                idx = hold_to(index, H)
                return Candidate(kind, label, progress(idx, bounds),
                                 feats[torch.from_numpy(idx)])

            trial = Trial(task, variant, int(s), demo_feat[torch.from_numpy(didx)])
            trial.candidates.append(cand("full", "in order", np.arange(M)))
            seen: set[tuple[int, ...]] = {tuple(range(k))}
            while len(seen) < perms + 1:
                perm = tuple(int(i) for i in rng.permutation(k))
                if perm not in seen:
                    seen.add(perm)
                    replay = permuted_index(bounds, list(perm))
                    trial.candidates.append(cand("order", f"order {perm}", replay))
            for kk in range(k):
                stop = np.arange(max(1, bounds[kk]))
                trial.candidates.append(cand("coverage", f"stop after {kk}", stop))
            for f in (2, 3):
                trial.candidates.append(cand("speed", f"{f}x faster", speed_index(M, f)))
                trial.candidates.append(cand("speed", f"{f}x slower", speed_index(M, 1 / f)))
            trial.candidates.append(cand("speed", "pause 30", pause_index(M, M // 2, 30)))
            for r, rs in enumerate(data["random"][s]):
                rf = metaworld_reward_features(rs, scale=scale).double()
                held = torch.from_numpy(hold_to(np.arange(len(rf)), H))
                trial.candidates.append(Candidate("random", f"random {r}", 0.0, rf[held]))
            trials.append(trial)
    return trials


# ------------------------------------------------------------------------ methods
def tau_from_cost_scale(demo: torch.Tensor) -> float:
    """The documented rule: the median Euclidean distance between two demo frames."""
    from orca_torch.functional import cost_matrix

    c = cost_matrix(demo, demo, metric="euclidean")
    off = c[~torch.eye(c.shape[0], dtype=torch.bool)]
    return float(off.median().clamp_min(1e-6)) if off.numel() else 1.0


def _module_orca(scale: str):
    """``fn(cost, tau, x, demo)``: ORCA through the reward module, ``ORCAReward(scale=scale)``
    (a fresh module per trial, so a first-episode factor is fixed on the trial's first
    candidate, the in-order one)."""
    from orca_torch.rewards import ORCAReward

    def fn(cost: torch.Tensor, tau: float, x: torch.Tensor, demo: torch.Tensor) -> torch.Tensor:
        module = ORCAReward(demo, tau=tau, metric="euclidean", scale=scale, reward_limit=None)
        with torch.no_grad():
            return module(x)

    return fn


def methods() -> dict[str, object]:
    """Row name -> ``fn(cost (C, H, N) float64, tau, x (C, H, F), demo (N, F)) -> (C, H)``."""
    from orca_torch.functional import get_reward_fn, reward_fn_names

    out: dict[str, object] = {}
    for name in reward_fn_names():
        if name == "orca":
            out[name] = lambda c, tau, *_: get_reward_fn("orca", tau=tau)(c)
            out["orca (bounded)"] = _module_orca("bounded")
            out["orca (tau=1)"] = lambda c, tau, *_: get_reward_fn("orca", tau=1.0)(c)
            out["orca (tau=10)"] = lambda c, tau, *_: get_reward_fn("orca", tau=10.0)(c)
            out["orca (calibrated)"] = _module_orca("calibrated")
            out["orca (progress)"] = _module_orca("progress")
        else:
            out[name] = lambda c, tau, *_, n=name: get_reward_fn(n)(c)
    return out


# ------------------------------------------------------------------------ scoring
def score_trials(trials: list[Trial], fns: dict[str, object]) -> list[dict]:
    """Summed rewards of every candidate of every trial, per method."""
    from orca_torch.functional import cost_matrix

    rows = []
    for trial in trials:
        x = torch.stack([c.features for c in trial.candidates])  # (C, H, F)
        cost = cost_matrix(x, trial.demo, metric="euclidean")  # (C, H, N)
        tau = tau_from_cost_scale(trial.demo)
        scores = {}
        for name, fn in fns.items():
            scores[name] = fn(cost, tau, x, trial.demo).sum(-1).tolist()
        rows.append({
            "task": trial.task, "demo": trial.demo_variant, "seed": trial.learner_seed,
            "tau": tau, "N": int(trial.demo.shape[0]),
            "kinds": [c.kind for c in trial.candidates],
            "labels": [c.label for c in trial.candidates],
            "progress": [c.progress for c in trial.candidates],
            "scores": scores,
        })
    return rows


def summarize(rows: list[dict]) -> dict[str, dict[str, float]]:
    """Per method: the top-1 rates of each failure mode and the mean Spearman correlations."""
    names = list(rows[0]["scores"]) if rows else []
    out: dict[str, dict[str, float]] = {}
    for name in names:
        hits: dict[str, list[float]] = {m: [] for m in (*MODES, "demo", "learner")}
        rho: dict[str, list[float]] = {"aligned": [], "misaligned": []}
        growth: list[float] = []
        spread: list[float] = []
        for row in rows:
            s = np.asarray(row["scores"][name], dtype=np.float64)
            kinds = np.asarray(row["kinds"])
            prog = np.asarray(row["progress"])
            full = float(s[kinds == "full"][0])
            neg = s[prog < 1.0]
            for mode in MODES:
                hits[mode].append(float(beats_all(full, s[(kinds == mode) & (prog < 1.0)])))
            if row["demo"] == "aligned":
                for v in s[(kinds == "speed") & (prog == 1.0)]:
                    hits["learner"].append(float(beats_all(float(v), neg)))
            else:
                hits["demo"].append(float(beats_all(full, neg)))
            r = spearman(s, prog)
            if not math.isnan(r):
                rho["aligned" if row["demo"] == "aligned" else "misaligned"].append(r)
            rand = np.abs(s[kinds == "random"])
            if len(rand):
                growth += [_log10_ratio(abs(full), v) for v in rand]
                spread.append(_log10_ratio(float(rand.max()), float(rand.min())))
        out[name] = {
            **{f"top1_{m}": float(np.mean(v)) if v else math.nan for m, v in hits.items()},
            **{f"spearman_{m}": float(np.mean(v)) if v else math.nan for m, v in rho.items()},
            "log10_growth": float(np.median(growth)) if growth else math.nan,
            "log10_spread": float(np.median(spread)) if spread else math.nan,
        }
    return out


def _log10_ratio(a: float, b: float) -> float:
    """``log10(a / b)`` for ``a, b >= 0``: +inf when only ``b`` is 0, 0 when both are."""
    if b == 0.0:
        return 0.0 if a == 0.0 else math.inf
    if a == 0.0:
        return -math.inf
    return math.log10(a) - math.log10(b)


COLUMNS = [
    ("top1_order", "(a) order"),
    ("top1_coverage", "(b) coverage"),
    ("top1_demo", "(c) misaligned demo"),
    ("top1_learner", "(c) learner at other speed"),
    ("top1_random", "(d) random policy"),
    ("spearman_aligned", "Spearman, aligned demo"),
    ("spearman_misaligned", "Spearman, misaligned demos"),
    ("log10_growth", "growth: in order / random"),
    ("log10_spread", "spread: random / random"),
]


def _ratio_text(log10: float) -> str:
    """``10 ** log10`` as ``"0.31x"``, ``"42x"`` or ``"1.9e27x"`` (no float overflow)."""
    if math.isinf(log10):
        return "inf" if log10 > 0 else "0"
    if abs(log10) < 3:
        v = 10**log10
        return f"{v:.0f}x" if v >= 10 else f"{v:.2g}x"
    e = math.floor(log10)
    return f"{10 ** (log10 - e):.1f}e{e}x"


def markdown(summary: dict[str, dict[str, float]]) -> str:
    """The quality table: top-1 rates as percentages, correlations with 2 decimals."""
    head = "| method | " + " | ".join(h for _, h in COLUMNS) + " |"
    lines = [head, "|---" * (len(COLUMNS) + 1) + "|"]
    for name, vals in summary.items():
        cells = []
        for key, _ in COLUMNS:
            v = vals.get(key, math.nan)
            if math.isnan(v):
                cells.append("-")
            elif key.startswith("top1"):
                cells.append(f"{100 * v:.0f}%")
            elif key.startswith("log10"):
                cells.append(_ratio_text(v))
            else:
                cells.append(f"{v:+.2f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    p.add_argument("--demo-seed", type=int, default=0)
    p.add_argument("--learner-seeds", type=int, default=3, help="learner seeds 1..n per task")
    p.add_argument("--randoms", type=int, default=2, help="random-policy rollouts per seed")
    p.add_argument("--perms", type=int, default=4, help="out-of-order replays per trial")
    p.add_argument("--quick", action="store_true", help="only the aligned and fast demos")
    p.add_argument("--out", default=str(RESULTS / "quality.json"))
    p.add_argument("--no-cache", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    seeds = list(range(1, args.learner_seeds + 1))
    fns = methods()
    rows: list[dict] = []
    t0 = time.perf_counter()
    for task in args.tasks:
        data = rollouts(task, args.demo_seed, seeds, args.randoms,
                        cache=None if args.no_cache else CACHE)
        trials = build_trials(task, data, perms=args.perms)
        if args.quick:
            trials = [t for t in trials if t.demo_variant in ("aligned", "fast")]
        rows += score_trials(trials, fns)
        print(f"{task}: {len(trials)} trials, {len(trials[0].candidates)} candidates each "
              f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    summary = summarize(rows)
    table = markdown(summary)
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"tasks": args.tasks, "learner_seeds": seeds, "demo_seed": args.demo_seed,
            "segments": SEGMENTS, "randoms": args.randoms, "perms": args.perms,
            "quick": args.quick, "seconds": time.perf_counter() - t0,
            "torch": torch.__version__}
    out.write_text(json.dumps({"meta": meta, "summary": summary, "trials": rows}, indent=1))
    out.with_suffix(".md").write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
