"""The package's shape: modules reach each other through public names only, the library
layers never import the layers that use them, and importing the reward never imports the
experiment layer (protocol, launch, stats, plots)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# the library (bottom) and the layers that use it, as the README's picture draws them
LIBRARY = ("functional", "rewards", "encoders", "encoder_files", "frame_cnn", "transforms",
           "fileio", "gaifo", "resnet", "errors")
USERS = ("tasks", "agents", "training", "cli")
EXPERIMENT = ("orca_torch.training.protocol", "orca_torch.training.launch",
              "orca_torch.training.stats", "orca_torch.training.plots")


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(root: Path, dotted: str) -> bool:
    p = root.joinpath(*dotted.split("."))
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


def private_imports(root: Path, package: str) -> list[str]:
    """``FILE:LINE: what`` for each use of another module's private name in ``package``
    under ``root``: ``from m import _x``, ``m._x`` on an imported module ``m``, and a
    private module imported from outside its own package (a ``_name`` module is private to
    the package it sits in: its siblings may import it)."""
    found = []
    for path in sorted((root / package).rglob("*.py")):
        me = _module_name(root, path)
        home = me if path.name == "__init__.py" else me.rpartition(".")[0]
        tree = ast.parse(path.read_text(), str(path))
        modules: dict[str, str] = {}
        where = f"{path.relative_to(root)}"
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = home.split(".")[: len(home.split(".")) - node.level + 1]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                if source.split(".")[0] != package:
                    continue
                for alias in node.names:
                    full = f"{source}.{alias.name}"
                    if _is_module(root, full):
                        modules[alias.asname or alias.name] = full
                        if _private(alias.name) and source != home:
                            found.append(f"{where}:{node.lineno}: the private module {full}")
                    elif _private(alias.name) and source != me:
                        found.append(f"{where}:{node.lineno}: {alias.name} from {source}")
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] == package and alias.asname:
                        modules[alias.asname] = alias.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in modules and _private(node.attr)):
                found.append(f"{where}:{node.lineno}: {node.value.id}.{node.attr} "
                             f"({modules[node.value.id]})")
    return sorted(set(found))


def test_the_check_finds_each_kind_of_private_use(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "_impl.py").write_text("X = 1\n")
    (pkg / "sub" / "a.py").write_text("_hidden = 1\nopen_ = 2\n")
    (pkg / "sub" / "ok.py").write_text(
        "from pkg.sub import _impl\nfrom pkg.sub.a import open_\nfrom . import a\n"
        "y = a.open_ + _impl.X\n")
    (pkg / "b.py").write_text(
        "from pkg.sub.a import _hidden\nfrom pkg.sub import _impl\nfrom pkg.sub import a\n"
        "z = a._hidden\nfrom .sub.a import _hidden as h\n")
    found = private_imports(tmp_path, "pkg")
    assert found == [
        "pkg/b.py:1: _hidden from pkg.sub.a",
        "pkg/b.py:2: the private module pkg.sub._impl",
        "pkg/b.py:4: a._hidden (pkg.sub.a)",
        "pkg/b.py:5: _hidden from pkg.sub.a",
    ], found


def test_no_module_imports_a_private_name_of_another():
    found = private_imports(ROOT, "orca_torch")
    assert not found, ("modules use each other's private names; make the name public (and "
                       "say so in its docstring) or move the code:\n" + "\n".join(found))


def _imported_orca_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and not node.level and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return {n for n in names if n.startswith("orca_torch.")}


def test_the_library_layers_never_import_the_layers_that_use_them():
    wrong = []
    for part in LIBRARY:
        base = ROOT / "orca_torch" / part
        files = sorted(base.rglob("*.py")) if base.is_dir() else [base.with_suffix(".py")]
        for path in files:
            for name in _imported_orca_modules(path):
                if name.split(".")[1] in USERS:
                    wrong.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not wrong, "\n".join(wrong)


def test_importing_the_reward_imports_no_experiment_code():
    code = ("import sys, orca_torch\nfrom orca_torch import ORCAReward, SequenceReward\n"
            "from orca_torch.transforms import ORCARewardTransform\n"
            "print('\\n'.join(m for m in sys.modules if m.startswith('orca_torch')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    loaded = set(done.stdout.split())
    assert "orca_torch.rewards.sequence" in loaded  # the probe saw the modules
    assert not loaded & set(EXPERIMENT), sorted(loaded & set(EXPERIMENT))
    assert not {m for m in loaded if m.split(".")[1:2] and m.split(".")[1] in USERS}, sorted(
        loaded)


def _imports_of_benchmarks(path: Path) -> list[str]:
    """``LINE: what`` for each way ``path`` reaches a benchmark script's code: an import of
    ``benchmarks``, or a load of a file under ``benchmarks/`` by its path."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found += [f"{node.lineno}: import {a.name}" for a in node.names
                      if a.name.split(".")[0] == "benchmarks"]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (
                (node.module or "").split(".")[0] == "benchmarks"):
            found.append(f"{node.lineno}: from {node.module} import ...")
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(
                node.func, "id", "")) in ("spec_from_file_location", "run_path", "import_module"):
            text = ast.unparse(node)
            if "benchmarks" in text:
                found.append(f"{node.lineno}: {text[:80]}")
    return found


def test_the_check_finds_each_way_of_reaching_a_benchmark_script(tmp_path):
    bad = tmp_path / "test_x.py"
    bad.write_text("import benchmarks.kernel_ab\nfrom benchmarks.call_overhead import measure\n"
                   "import runpy\nrunpy.run_path('benchmarks/plots.py')\n"
                   "from orca_torch import functional\n")
    assert [f.split(":")[0] for f in _imports_of_benchmarks(bad)] == ["1", "2", "4"]


def test_no_library_test_imports_a_benchmark_script():
    """Tests of benchmark scripts live beside them, in benchmarks/tests/."""
    found = {str(p.relative_to(ROOT)): f for p in sorted((ROOT / "tests").rglob("*.py"))
             if (f := _imports_of_benchmarks(p))}
    assert not found, f"move these tests to benchmarks/tests/: {found}"
