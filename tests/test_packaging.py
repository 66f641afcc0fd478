"""What an installed package needs: every kernel source ships, the torch fallback is loud
about its cause and cost, the CLI starts without torch and names a missing extra.

The built wheel and sdist themselves are installed and run by ``.ci/check_install``.
"""

from __future__ import annotations

import fnmatch
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import tomllib

from orca_torch.functional import _native

ROOT = Path(__file__).resolve().parents[1]
CSRC = ROOT / "orca_torch" / "functional" / "_csrc"


def _includes() -> set[str]:
    names = set()
    for f in CSRC.iterdir():
        names |= set(re.findall(r'#include\s+"([^"]+)"', f.read_text()))
    return names


def test_every_included_header_is_known_and_shipped():
    """A header a kernel includes is listed in _native (it keys the cache) and matched by
    the package data of the wheel and by MANIFEST.in for the sdist."""
    included = _includes()
    assert included, "no #include found: the parse is wrong"
    assert included <= set(_native._HEADERS), included - set(_native._HEADERS)
    assert set(_native._HEADERS) <= {f.name for f in CSRC.iterdir()}
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"]["orca_torch.functional"]
    manifest = (ROOT / "MANIFEST.in").read_text()
    for f in CSRC.iterdir():
        assert any(fnmatch.fnmatch(f"_csrc/{f.name}", g) for g in globs), (f.name, globs)
        assert f"*{f.suffix}" in manifest, (f.name, manifest)


@pytest.fixture
def fresh_native(monkeypatch, tmp_path):
    """_native as if never loaded, building into an empty cache; restored afterwards."""
    names = ("_lib", "_error", "_tried", "_lib_path", "_build_command", "_kernels",
             "_SMOOTH_LANES32")
    saved = {name: getattr(_native, name) for name in names}
    monkeypatch.setenv("ORCA_TORCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("ORCA_TORCH_NATIVE", raising=False)
    _native._lib, _native._error, _native._tried, _native._kernels = None, None, False, {}
    yield tmp_path
    for name, value in saved.items():
        setattr(_native, name, value)


def _warning_of_load() -> str:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert _native._load() is None
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1, messages
    return messages[0]


def test_missing_header_warning_names_the_file_the_cost_and_the_fix(fresh_native, monkeypatch):
    partial = fresh_native / "csrc"
    shutil.copytree(CSRC, partial)
    (partial / "common.h").unlink()
    monkeypatch.setattr(_native, "_CSRC", partial)
    message = _warning_of_load()
    assert "common.h" in message and str(partial) in message
    assert "20-50x slower" in message and "us a rollout" in message
    assert "reinstall" in message and "native_info()" in message
    assert "ORCA_TORCH_NATIVE=0" in message
    info = _native.info()
    assert not info.available and info.backend == "torch" and "common.h" in info.reason


def test_missing_compiler_warning_says_how_to_get_one(fresh_native, monkeypatch):
    monkeypatch.setattr(_native, "_compiler", lambda: None)
    message = _warning_of_load()
    assert "no C compiler found" in message and "apt-get install gcc" in message
    assert "slower" in message


def test_the_first_compile_says_so_on_stderr(fresh_native, monkeypatch, capsys):
    """The first use compiles the kernels, which took minutes on a loaded machine in
    silence (issue 42): it says so, once, where the cache is (the compiler stubbed here)."""
    calls = []
    monkeypatch.setattr(_native, "_compile",
                        lambda cc, flags, target: calls.append(flags) or "stubbed")
    monkeypatch.setattr(_native, "_compiler", lambda: "cc")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert _native._load() is None
    err = capsys.readouterr().err
    assert calls and err.count("orca_torch: compiling the C kernels for this CPU (first use; "
                               f"cached in {fresh_native / 'cache'})") == 1, err


def test_a_compile_error_is_quoted_by_its_error_line(fresh_native, monkeypatch):
    broken = fresh_native / "csrc"
    shutil.copytree(CSRC, broken)
    (broken / "common.h").write_text("#error this header is broken on purpose\n")
    monkeypatch.setattr(_native, "_CSRC", broken)
    message = _warning_of_load()
    assert "this header is broken on purpose" in message and "failed" in message


@pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")
def test_native_info_reports_the_build():
    import orca_torch.functional as F

    info = F.native_info()
    assert info.available and info.reason is None and info.backend == "native"
    assert info.library is not None and info.library.exists()
    assert info.build is not None and "-O3" in info.build


def test_orca_torch_march_picks_the_tuned_build_and_refuses_other_flags(fresh_native,
                                                                       monkeypatch):
    monkeypatch.setenv("ORCA_TORCH_MARCH", "x86-64-v2")
    tuned, portable = _native._flag_sets()
    assert tuned[0] == "-march=x86-64-v2" and "-march" not in " ".join(portable)
    # every build skips trapping-math (the AVX2 vectorisation of the smooth kernel needs it)
    assert "-fno-trapping-math" in tuned and "-fno-trapping-math" in portable
    monkeypatch.setenv("ORCA_TORCH_MARCH", "native -O0")
    message = _warning_of_load()
    assert "ORCA_TORCH_MARCH='native -O0' is not a -march value" in message
    assert "unset it" in message


@pytest.mark.skipif(_native._cpu_flags() is None or _native._compiler() is None,
                    reason="needs /proc/cpuinfo (x86-64 Linux) and a C compiler")
@pytest.mark.parametrize("march, lacking, says", [
    ("skylake-avx512", ("avx512f", "avx512bw"), "uses instructions this CPU lacks (avx512bw, "
                                                "avx512f are not in /proc/cpuinfo)"),
    ("x86-64-v33", (), "ORCA_TORCH_MARCH='x86-64-v33' is not a -march value cc knows"),
])
def test_an_orca_torch_march_this_cpu_cannot_run_builds_the_generic_kernels_and_says_why(
        fresh_native, monkeypatch, march, lacking, says):
    import platform

    if platform.machine() != "x86_64":
        pytest.skip("the -march values are x86-64 ones")
    flags = _native._cpu_flags() - set(lacking)
    monkeypatch.setattr(_native, "_cpu_flags", lambda: flags)
    monkeypatch.setattr(_native, "_compiler", lambda: "cc")
    monkeypatch.setenv("ORCA_TORCH_MARCH", march)
    built = []
    monkeypatch.setattr(_native, "_compile", lambda cc, fl, target, *a: built.append(fl) or "x")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _native._load()
    messages = [str(w.message) for w in caught]
    assert any(says in m and "building the generic kernels instead" in m for m in messages)
    assert built and all(not any(f.startswith("-march") for f in fl) for fl in built), built


def test_a_kernel_cache_keeps_no_temporaries_of_a_killed_compile(fresh_native, monkeypatch):
    cache = fresh_native / "cache"
    cache.mkdir()
    stale, fresh = cache / "orca_kernel_x.so.abc.tmp", cache / "orca_kernel_y.so.def.tmp"
    stale.write_bytes(b"half"), fresh.write_bytes(b"at work")
    os.utime(stale, (0, 0))
    monkeypatch.setattr(_native, "_compile", lambda *a: "stop here")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _native._load()
    assert not stale.exists() and fresh.exists()


def test_a_full_disk_while_compiling_says_so(fresh_native, monkeypatch):
    def full(*a, **k):
        return subprocess.CompletedProcess(a, 1, "", "cc1: fatal error: cannot write "
                                           "x.o: No space left on device")

    monkeypatch.setattr(_native.subprocess, "run", full)
    message = _warning_of_load()
    assert "is full" in message and "ORCA_TORCH_CACHE" in message and "MiB free" in message


def _run(*code_or_args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *code_or_args], capture_output=True, text=True,
                          cwd=ROOT)


def test_help_imports_no_torch():
    probe = ("import sys, orca_torch, orca_torch.cli as c; c.build_parser(['--help']); "
             "c.build_parser(['train']); print(sorted(m for m in ('torch', 'tensordict', "
             "'torchrl', 'scipy', 'numpy') if m in sys.modules))")
    proc = _run("-c", probe)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]", proc.stdout
    out = _run("-m", "orca_torch", "--help").stdout
    for name in ("quickstart", "demos", "train", "protocol", "plot"):
        assert name in out


def test_a_missing_extra_is_named_with_its_install_line(monkeypatch, capsys):
    """Whether the module of a command fails to import or the command meets the missing
    module while running, the error names the extra, never 'unrecognized arguments'."""
    import importlib

    from orca_torch import cli

    real = importlib.import_module

    def no_tasks(name, *a, **k):
        if name == "orca_torch.tasks.cli":
            raise ModuleNotFoundError("No module named 'gymnasium'", name="gymnasium")
        return real(name, *a, **k)

    monkeypatch.setattr(cli.importlib, "import_module", no_tasks)
    assert cli.main(["demos", "collect", "--task", "door-close-v3"]) == 2
    err = capsys.readouterr().err
    assert "'demos' needs the 'envs' extra" in err and "pip install 'orca_torch[envs]'" in err
    assert "unrecognized" not in err

    def train_without_gym(args):
        raise ModuleNotFoundError("No module named 'metaworld'", name="metaworld")

    monkeypatch.setattr(cli.importlib, "import_module", real)
    parser = cli.build_parser(["train"])
    args = parser.parse_args(["train"])
    monkeypatch.setattr(cli, "build_parser", lambda argv=None: _Fixed(parser, args))
    args.func = train_without_gym
    assert cli.main(["train"]) == 2
    err = capsys.readouterr().err
    assert "'train' needs the 'envs' extra (No module named 'metaworld')" in err


class _Fixed:
    """A parser that returns the given namespace (to swap a command's function)."""

    def __init__(self, parser, args):
        self.parser, self.args = parser, args

    def parse_args(self, argv):
        return self.args

    def print_help(self):
        self.parser.print_help()


def test_missing_extra_messages():
    from orca_torch.errors import missing_extra

    assert missing_extra(ModuleNotFoundError("x", name="matplotlib.pyplot")) == (
        "needs the 'plot' extra (x): pip install 'orca_torch[plot]'")
    wandb = missing_extra(ModuleNotFoundError("x", name="wandb"))
    assert wandb == "needs wandb (x): pip install wandb"
    assert missing_extra(ModuleNotFoundError("x", name="not_an_extra")) is None
    assert missing_extra(ValueError("gymnasium")) is None


def test_quickstart_prints_readmes_table_and_its_backend():
    out = _run("-m", "orca_torch", "quickstart").stdout
    readme = (ROOT / "README.md").read_text()
    block = readme.split("It prints:\n\n```text\n", 1)[1].split("```", 1)[0]
    table = [line for line in block.splitlines() if not line.startswith("Backend:")]
    assert "\n".join(table).strip() in out
    info = _native.info()
    expected = "Backend: native C kernels" if info.available else "Backend: torch, the slower"
    assert expected in out


def test_every_command_builds_its_parser_alone_and_all_together():
    """A module that registers several commands (train and protocol) does not clash with
    the placeholders of the others."""
    from orca_torch import cli

    everything = cli.build_parser()
    names = set(next(a for a in everything._actions if a.dest == "command").choices)
    assert {"train", "protocol", "demos", "plot", "quickstart"} <= names, names
    for name in sorted(names):
        parser = cli.build_parser([name])
        sub = next(a for a in parser._actions if a.dest == "command")
        assert set(sub.choices) == names, name
        # the command's own parser, not a placeholder (which has only the hidden 'rest')
        assert [a.dest for a in sub.choices[name]._actions] != ["rest"], name
