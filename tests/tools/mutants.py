"""Hand mutants of orca_torch: realistic one-point bugs, each applied alone to a clone of
HEAD, with the tests that should notice it run there; reports killed and survived.

Run (from the checkout, after committing what you want tested): ``python tests/tools/mutants.py``
(``--only NAME`` for one or more mutants, ``--list`` to list them, ``--jobs N`` to run N at once).

Each mutant names a file, an exact text that must occur in it once, its replacement, and the
tests (pytest arguments) that should fail on it. The clone is made with ``git clone`` of
HEAD into a temporary folder (uncommitted changes are not in it); the native kernels are
built there into their own cache (``ORCA_TORCH_CACHE``, keyed by the sources, so a mutant
of the C code gets its own build). First the tests of the selected mutants run once on the
unmutated clone: they must pass, or the run stops (a failing test kills every mutant for
nothing). A mutant is *killed* when its tests fail (or error, or time out), *survived* when
they pass. Exit status: 0 when every mutant is killed, 1 when any survived, 2 when the
baseline fails or a mutant's text is not in its file once (a stale mutant: update it).

The list holds the third round's mutants (issue 40: one for each survivor it lists, at its
line in today's code) and what this round added, and the survivors of earlier rounds (issue
23's) with the tests written to kill them. Issue 24's mutants of the CPython extension went
with the extension (issue 37); a kernel signature's mutant stands in their place.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


@dataclasses.dataclass(frozen=True)
class Mutant:
    name: str
    file: str
    old: str
    new: str
    tests: tuple[str, ...]
    why: str  # the bug, in words


def _m(name, file, old, new, tests, why):
    return Mutant(name, file, old, new, tuple([tests] if isinstance(tests, str) else tests),
                  why)


E, G, R, T = ("orca_torch/encoders.py", "orca_torch/tasks/_gym.py",
              "orca_torch/training/resume.py", "orca_torch/transforms.py")

MUTANTS: list[Mutant] = [
    # ------------------------------------------------------------ round 3 (issue 40)
    _m("frames-float-read-channels-last", E,
       "        channels_last = last_ok and not first_ok\n",
       "        channels_last = last_ok\n",
       "tests/test_encoders.py::test_a_float_frame_that_fits_both_layouts_is_read_channels_first",
       "encoders.py:84: a float (3, H, 3) frame is read channels-last"),
    _m("resnet-resize-without-antialias", E,
       'x, size=(self.size, self.size), mode="bilinear", align_corners=False, antialias=True\n',
       'x, size=(self.size, self.size), mode="bilinear", align_corners=False, antialias=False\n',
       "tests/test_encoders.py::test_the_encoders_resize_with_antialiasing",
       "encoders.py:371: the ResNet encoder resizes without antialiasing"),
    _m("resnet-resize-width-only", E,
       "        if self.size is not None and tuple(x.shape[-2:]) != (self.size, self.size):\n"
       "            x = F.interpolate(\n",
       "        if self.size is not None and x.shape[-1] != self.size:\n"
       "            x = F.interpolate(\n",
       "tests/test_encoders.py::test_non_square_frames_are_resized_to_the_encoder_size",
       "encoders.py:369: a non-square frame of the right width is not resized"),
    _m("resize-frame-height-only", G,
       "    if frame.shape[0] == size and frame.shape[1] == size:\n",
       "    if frame.shape[0] == size:\n",
       "tests/training/test_frame_reward.py::"
       "test_a_non_square_frame_is_resized_to_a_square_even_with_one_side_right",
       "tasks/_gym.py:59: a non-square frame of the right height is returned unresized"),
    _m("resume-accepts-an-empty-buffer", R,
       "    if len(run.rb) != want and not (capacity is None and 0 < len(run.rb) < step):\n",
       "    if len(run.rb) and len(run.rb) != want and not (capacity is None and 0 < len(run.rb)"
       " < step):\n",
       "tests/training/test_run_files.py::test_a_checkpoint_whose_buffer_does_not_hold_its_steps_is_refused",
       "resume.py:186: an empty buffer at step > 0 is accepted"),
    _m("resume-accepts-a-short-buffer", R,
       "    if len(run.rb) != want and not (capacity is None and 0 < len(run.rb) < step):\n",
       "    if len(run.rb) > want and not (capacity is None and 0 < len(run.rb) < step):\n",
       "tests/training/test_run_files.py::test_a_checkpoint_whose_buffer_does_not_hold_its_steps_is_refused",
       "a buffer shorter than the checkpoint's step (empty or older) is accepted"),
    _m("resume-options-not-merged", R,
       "            wanted[name] = {**old[name], **wanted[name]}\n",
       "            wanted[name] = wanted[name]\n",
       "tests/training/test_training_loop.py::"
       "test_options_given_again_on_resume_are_merged_with_the_saved_ones",
       "resume.py:65: options given again on --resume are not merged with the saved ones"),
    _m("n-step-shifts-truncated", T,
       'skip = {reward_key[1:], ("done",), ("truncated",)}',
       'skip = {reward_key[1:], ("done",)}',
       "tests/test_transforms.py::test_n_step_returns_keep_done_and_truncated_one_step",
       "transforms.py:747: the n-step shift moves truncated"),
    _m("stream-progress-counts-padding", T,
       "cols >= (lengths - 1)[:, None]",
       "cols >= lengths[:, None]",
       "tests/test_transforms.py::test_progress_with_ragged_demos_counts_each_demo_s_own_subgoals",
       "transforms.py:479: the streaming progress counts a ragged demo's padded column"),
    _m("one-demo-index-shape-swapped", "orca_torch/rewards/scales.py",
       '(B,) if module.pool == "trajectory" else (B, T),',
       '(B, T) if module.pool == "trajectory" else (B,),',
       "tests/rewards/test_modules.py::test_demo_index_has_the_pool_s_shape_with_one_demo_as_with_several",
       "scales.py:352: one demo's demo_index shape swapped between the pools"),
    _m("reward-at-the-limit-refused", "orca_torch/rewards/scales.py",
       "if top <= limit and math.isfinite(top):",
       "if top < limit and math.isfinite(top):",
       "tests/rewards/test_modules.py::"
       "test_a_reward_exactly_at_reward_limit_is_accepted_and_one_beyond_it_is_not",
       "scales.py:308: a reward exactly at reward_limit is refused"),
    _m("schedule-stage-of-zero-steps", "orca_torch/rewards/spec.py",
       "or int(steps) <= 0:",
       "or int(steps) < 0:",
       "tests/rewards/test_spec.py::test_a_reward_schedule_stage_of_zero_steps_is_refused",
       "spec.py:197: a schedule stage of 0 steps is accepted"),
    _m("tau-check-all-stages", "orca_torch/rewards/spec.py",
       "        if tau is not None and not any(\n",
       "        if tau is not None and not all(\n",
       "tests/rewards/test_spec.py::test_tau_is_taken_when_any_reward_of_a_schedule_uses_it",
       "spec.py:318: --tau refused unless every stage uses it"),
    _m("n-step-keeps-excluded-keys", T,
       "        if self.exclude_keys:  # before the n-step gathers, which would copy them\n",
       "        if self.exclude_keys and self.n_steps == 1:\n",
       "tests/test_transforms.py::test_excluded_keys_are_left_out_with_or_without_n_step_returns",
       "transforms.py:717: exclude_keys skipped when n_steps > 1 (was caught after ~580 s)"),
    _m("config-compares-run-independent-fields", "orca_torch/training/config.py",
       "        names = [f.name for f in dataclasses.fields(TrainConfig)\n"
       "                 if f.name not in RUN_INDEPENDENT]\n",
       "        names = [f.name for f in dataclasses.fields(TrainConfig)]\n",
       "tests/training/test_training_loop.py::"
       "test_configs_differ_only_in_the_fields_that_change_what_a_run_computes",
       "config.py:571: run-independent fields compared (was caught after ~280 s)"),
    _m("config-no-names-means-all", "orca_torch/training/config.py",
       "    if names is None:\n        names = [f.name for f in dataclasses.fields(TrainConfig)\n",
       "    if not names:\n        names = [f.name for f in dataclasses.fields(TrainConfig)\n",
       "tests/training/test_training_loop.py::"
       "test_configs_differ_only_in_the_fields_that_change_what_a_run_computes",
       "config.py:570: an empty selection of fields compares every field"),
    # ------------------------------------------------------------ round 3: what it added
    _m("scripted-resize-width-only", E,
       "                if self.size is not None and tuple(x.shape[-2:]) != (self.size, "
       "self.size):\n",
       "                if self.size is not None and x.shape[-1] != self.size:\n",
       "tests/test_encoders.py::test_non_square_frames_are_resized_to_the_encoder_size",
       "ScriptedEncoder: a non-square frame of the right width is not resized"),
    _m("trained-resize-without-antialias", "orca_torch/frame_cnn.py",
       "                              align_corners=False, antialias=True)\n",
       "                              align_corners=False, antialias=False)\n",
       "tests/test_frame_cnn.py::"
       "test_non_square_frames_are_resized_to_the_trained_size_with_antialiasing",
       "TrainedFrameEncoder resizes without antialiasing"),
    _m("trained-resize-height-only", "orca_torch/frame_cnn.py",
       "        if tuple(x.shape[-2:]) != (self.size, self.size):\n",
       "        if x.shape[-2] != self.size:\n",
       "tests/test_frame_cnn.py::"
       "test_non_square_frames_are_resized_to_the_trained_size_with_antialiasing",
       "TrainedFrameEncoder: a non-square frame of the right height is not resized"),
    _m("resize-frame-takes-floats", G,
       "    if (not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.dtype != np.uint8\n",
       "    if (not isinstance(frame, np.ndarray) or frame.ndim != 3\n",
       "tests/training/test_frame_reward.py::"
       "test_resize_frame_refuses_anything_but_one_uint8_frame_naming_its_shape",
       "resize_frame casts a float frame to garbage uint8"),
    _m("checkpoint-of-another-run-accepted", R,
       "        diff = config_differences(saved, json.loads(cfg.to_json()), names)\n",
       "        diff = {}\n",
       ["tests/training/test_run_files.py",
        "-k", "resume_refuses_a_run_file_that_disagrees and another"],
       "a checkpoint of another run (or config.json of another) is resumed"),
    _m("buffer-dump-of-another-run-accepted", R,
       "            if got != want:\n",
       "            if got is None:\n",
       "tests/training/test_run_files.py::test_a_resume_refuses_a_buffer_dump_that_is_not_its_checkpoint_s",
       "a buffer dump of another run or step, with a manifest, is loaded"),
    _m("log-of-another-run-accepted", "orca_torch/training/logs.py",
       "        wrong = [k for k, v in rows[-1].items() if k in want and v != want[k]]\n",
       "        wrong = []\n",
       "tests/training/test_run_files.py::test_a_log_is_checked_against_the_checkpoint_s_last_evaluation",
       "a log whose last evaluation is not the checkpoint's is continued"),
    _m("log-rows-before-any-evaluation-kept", "orca_torch/training/logs.py",
       "        if last_row is not None and rows:\n",
       "        if False:\n",
       "tests/training/test_run_files.py::test_a_log_is_checked_against_the_checkpoint_s_last_evaluation",
       "a checkpoint before any evaluation keeps another run's log rows"),
    _m("stale-result-kept-on-resume", "orca_torch/training/loop.py",
       '            (run_dir / "result.json").unlink(missing_ok=True)\n',
       "            pass\n",
       "tests/training/test_run_files.py::"
       "test_a_checkpoint_one_step_behind_resumes_from_itself_and_its_log_rows",
       "a resumed run keeps the result.json of a later state"),
    # ------------------------------------------------------------ earlier rounds
    _m("demo-unit-scales-ignore-tau", "orca_torch/functional/shaping.py",
       "k * tau / (n * s.clamp_min(1e-300))",
       "k / (n * s.clamp_min(1e-300))",
       "tests/rewards/test_scales.py::test_demo_unit_scales_at_tau_other_than_one_match_the_reference",
       "issue 23: the calibrated and progress scales are right at tau = 1 only"),
    _m("infinite-reward-only-warns", "orca_torch/rewards/scales.py",
       '        if module.on_limit == "raise" or math.isinf(top):\n',
       '        if module.on_limit == "raise":\n',
       "tests/rewards/test_modules.py::test_an_infinite_reward_raises_even_with_on_limit_warn",
       "issue 23: an infinite reward with on_limit='warn' only warns"),
    _m("schedule-switches-a-step-late", "orca_torch/rewards/schedule.py",
       "            if step < bound:\n",
       "            if step <= bound:\n",
       "tests/rewards/test_modules.py::test_three_stage_schedule_switches_at_both_bounds_and_round_trips",
       "issue 23: a schedule's stage switches one step late"),
    _m("schedule-loads-a-contradicting-stage", "orca_torch/rewards/schedule.py",
       "            if index_i != self.index_at(step_i):\n",
       "            if False:\n",
       "tests/rewards/test_modules.py::test_schedule_refuses_a_state_whose_stage_contradicts_its_step",
       "issue 23: a schedule keeps a stage that contradicts its step"),
    _m("profile-counts-scores-at-tau", "orca_torch/training/stats.py",
       "(s[..., None, :] > taus[:, None])",
       "(s[..., None, :] >= taus[:, None])",
       "tests/training/test_stats.py::"
       "test_performance_profile_is_strictly_above_at_thresholds_equal_to_scores",
       "issue 23: the performance profile counts score >= tau"),
    _m("default-taus-from-the-lowest-score", "orca_torch/training/stats.py",
       "lo, hi = min(0.0, float(allx.min())), float(allx.max())",
       "lo, hi = float(allx.min()), float(allx.max())",
       "tests/training/test_stats.py::test_default_taus_on_all_positive_scores_start_at_zero",
       "issue 23: default thresholds start at the lowest score, not 0"),
    _m("atomic-write-in-place", "orca_torch/fileio.py",
       "        os.replace(tmp, path)\n    except BaseException as err:\n",
       "        path.write_bytes(Path(tmp).read_bytes())\n        os.unlink(tmp)\n"
       "    except BaseException as err:\n",
       "tests/training/test_run_files.py::test_an_atomic_replace_leaves_a_reader_of_the_old_file_whole",
       "issue 23: a run file rewritten in place (a reader sees half of each)"),
    _m("stream-ignores-ragged-demo-lengths", T,
       'scale=m.scaling.log_shape, demo_lengths=lengths, pool="step"',
       'scale=m.scaling.log_shape, demo_lengths=None, pool="step"',
       ["tests/test_streaming_rules.py::test_streaming_equals_offline_on_ragged_demos",
        "tests/test_streaming_rules.py::"
        "test_bounded_streams_per_step_pooling_and_refuses_a_trajectory_pooled_module"],
       "issue 23: streaming scales ragged demos as if each had the longest's length"),
    _m("threshold-advances-at-the-threshold", "orca_torch/functional/simple.py",
       "            advance = lp > log_threshold\n",
       "            advance = lp >= log_threshold\n",
       "tests/functional/test_exact_values.py::"
       "test_threshold_probability_exactly_at_threshold_does_not_advance",
       "issue 13: the threshold tracker advances at P == threshold"),
    _m("kernel-signature-int-widened", "orca_torch/functional/_native.py",
       '"orca_hard_fwd_one_{}": (_INT, (_P, _I64, _I64, _REAL, _P, _INT)),',
       '"orca_hard_fwd_one_{}": (_INT, (_P, _I64, _I64, _REAL, _P, _I64)),',
       "tests/functional/test_routes.py::test_every_kernel_signature_is_that_of_its_c_definition",
       "issue 37: a kernel's declared signature differs from its C definition"),
]


# ---------------------------------------------------------------------------- running
def _git_clone(dest: Path) -> str:
    """A clone of the checkout's HEAD (its commit, whatever branch the clone would pick)."""
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout.strip()
    subprocess.run(["git", "clone", "--quiet", "--no-checkout", str(ROOT), str(dest)],
                   check=True)
    subprocess.run(["git", "checkout", "--quiet", "--detach", head], cwd=dest, check=True)
    return head[:10]


def _env(clone: Path, cache: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(clone)
    env["ORCA_TORCH_CACHE"] = str(cache)
    env.pop("ORCA_TORCH_NATIVE", None)
    return env


def _pytest(clone: Path, env: dict[str, str], args, timeout: float) -> tuple[int | None, str]:
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
           "-o", "addopts=", "-rfE", *args]
    try:
        proc = subprocess.run(cmd, cwd=clone, env=env, capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, "timed out"
    return proc.returncode, proc.stdout + proc.stderr


def _summary(output: str) -> str:
    lines = [x for x in output.strip().splitlines() if x.strip()]
    return lines[-1].strip("= ") if lines else ""


def _killer(output: str) -> str:
    """The first failing test and its reason, from pytest's ``-ra`` summary (to see that
    a mutant was killed by what should notice it, not by a build or import error)."""
    for line in output.splitlines():
        if line.startswith(("FAILED ", "ERROR ")):
            return line if len(line) <= 200 else line[:197] + "..."
    return ""


def _outcome(rc: int | None, output: str) -> str:
    if rc is None:
        return "killed (timed out)"
    if rc == 0:
        return "survived" if re.search(r"\b\d+ passed", _summary(output)) else "error (none ran)"
    if rc == 1:
        return "killed"
    if rc == 2:
        return "killed (error)"
    return f"error (pytest exit {rc})"


def _copy_clone(clone: Path, dest: Path) -> None:
    shutil.copytree(clone, dest, symlinks=True, ignore=shutil.ignore_patterns(".git"))


def run_mutant(m: Mutant, clone: Path, env: dict[str, str], timeout: float
               ) -> tuple[str, str, float]:
    path = clone / m.file
    text = path.read_text()
    path.write_text(text.replace(m.old, m.new, 1))
    t0 = time.monotonic()
    try:
        rc, output = _pytest(clone, env, m.tests, timeout)
    finally:
        path.write_text(text)
    status = _outcome(rc, output)
    why = _killer(output) if status.startswith("killed") else ""
    return status, _summary(output) + (f"\n{'':22s}{why}" if why else ""), \
        time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run these mutants only")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--jobs", type=int, default=1, help="mutants run at once (default 1)")
    parser.add_argument("--timeout", type=float, default=900, help="seconds per mutant")
    parser.add_argument("--keep", action="store_true", help="keep the temporary clone")
    args = parser.parse_args(argv)
    names = [m.name for m in MUTANTS]
    assert len(set(names)) == len(names), "two mutants of one name"
    if args.list:
        for m in MUTANTS:
            print(f"{m.name:42s} {m.file}: {m.why}")
        return 0
    chosen = MUTANTS
    if args.only:
        unknown = sorted(set(args.only) - set(names))
        if unknown:
            parser.error(f"no mutant named {unknown}; see --list")
        chosen = [m for m in MUTANTS if m.name in args.only]

    work = Path(tempfile.mkdtemp(prefix="orca-mutants-"))
    try:
        clone, cache = work / "repo", work / "cache"
        commit = _git_clone(clone)
        env = _env(clone, cache)
        where = subprocess.run(
            [sys.executable, "-c", "import orca_torch; print(orca_torch.__file__)"],
            cwd=clone, env=env, capture_output=True, text=True).stdout.strip()
        if not where.startswith(str(clone)):
            print(f"the clone's tests would import orca_torch from {where!r}, not {clone}")
            return 2
        stale = [m for m in chosen if (clone / m.file).read_text().count(m.old) != 1]
        for m in stale:
            n = (clone / m.file).read_text().count(m.old)
            print(f"STALE {m.name}: its text occurs {n} times in {m.file} (once expected)")
        if stale:
            return 2
        print(f"{len(chosen)} mutants of {commit} in {clone}")
        tests = list(dict.fromkeys(t for m in chosen for t in m.tests if "-k" not in m.tests))
        for m in chosen:  # a -k selection runs alone
            if "-k" in m.tests:
                rc, output = _pytest(clone, env, m.tests, args.timeout)
                if rc != 0:
                    print(f"BASELINE FAILS for {m.name}: {_summary(output)}\n{output[-3000:]}")
                    return 2
        t0 = time.monotonic()
        rc, output = _pytest(clone, env, tests, args.timeout * 2)
        if rc != 0:
            print(f"BASELINE FAILS (the tests fail on the unmutated code): {_summary(output)}\n"
                  f"{output[-3000:]}")
            return 2
        print(f"baseline: {_summary(output)} ({time.monotonic() - t0:.0f} s)")

        def one(i_m):
            i, m = i_m
            here = clone if args.jobs == 1 else work / f"copy{i % args.jobs}"
            return m, run_mutant(m, here, _env(here, cache), args.timeout)

        if args.jobs > 1:
            for j in range(args.jobs):
                _copy_clone(clone, work / f"copy{j}")
        results = []
        # (one copy of the clone per worker; mutant i runs in copy i % jobs, one at a time)
        with concurrent.futures.ThreadPoolExecutor(max(1, args.jobs)) as pool:
            lanes = [[(i, m) for i, m in enumerate(chosen) if i % args.jobs == j]
                     for j in range(args.jobs)]

            def lane(items):
                out = []
                for item in items:
                    m, (status, summary, secs) = one(item)
                    print(f"{status:20s} {m.name:42s} {secs:6.0f} s  {summary}", flush=True)
                    out.append((m, status))
                return out

            for part in pool.map(lane, lanes):
                results += part
        killed = sum(s.startswith("killed") for _, s in results)
        survived = [m.name for m, s in results if s == "survived"]
        errors = [m.name for m, s in results if s.startswith("error")]
        print(f"\n{killed} killed, {len(survived)} survived, {len(errors)} errors "
              f"of {len(results)} mutants")
        if survived:
            print("survived: " + ", ".join(survived))
        if errors:
            print("errors: " + ", ".join(errors))
        return 1 if survived else (2 if errors else 0)
    finally:
        if args.keep:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
