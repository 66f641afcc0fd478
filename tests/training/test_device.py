"""``--device``: one device per run, decided once (TrainConfig.device), validated, not part of
what a run is (a run resumes on another device), and every part built on it."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from orca_torch.training.checkpoint import load_checkpoint_file
from orca_torch.training.config import (
    RESUMABLE_CHANGES,
    RUN_INDEPENDENT,
    TrainConfig,
    config_differences,
    resolve_device,
)
from orca_torch.training.loop import setup, train
from tests._tiny import run_main as _main
from tests._tiny import tiny_config as _cfg


def _tensors(obj, where="checkpoint"):
    """Every tensor in a nested checkpoint, with where it is."""
    if isinstance(obj, torch.Tensor):
        yield where, obj
    elif isinstance(obj, dict):
        for key, value in obj.items():
            yield from _tensors(value, f"{where}[{key!r}]")
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            yield from _tensors(value, f"{where}[{i}]")
    elif hasattr(obj, "items") and hasattr(obj, "keys"):  # a TensorDict
        for key, value in obj.items(include_nested=True, leaves_only=True):
            yield from _tensors(value, f"{where}[{key!r}]")


def test_explicit_cpu_keeps_every_part_on_the_cpu_and_resumes_with_another_device(tmp_path):
    train(_cfg(tmp_path, device="cpu"), stop_after_segments=1)
    ck = load_checkpoint_file(tmp_path / "checkpoint.pt")
    found = list(_tensors(ck))
    assert found and all(t.device.type == "cpu" for _, t in found), [
        w for w, t in found if t.device.type != "cpu"]
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["device"] == "cpu"
    # a config saved before the field existed resumes (device: the default, auto)
    del saved["device"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    # another --device value is no other run ("auto" is the CPU here too, without CUDA)
    run = setup(_cfg(tmp_path, device="auto"), resume=True, explicit={"device", "out"})
    try:
        # the run records what "auto" resolved to
        assert run.cfg.device == str(resolve_device("auto"))
        assert run.device == resolve_device("auto")
        if run.device.type == "cpu":
            for name, t in [*run.agent.named_parameters(), *run.agent.named_buffers(),
                            *run.reward.named_parameters(), *run.reward.named_buffers()]:
                assert t.device.type == "cpu", name
            assert run.rb.storage.device == torch.device("cpu")
    finally:
        run.logger.close()
    result = train(_cfg(tmp_path, device="auto"), resume=True, explicit={"device", "out"})
    assert result["step"] == 500


def test_cuda_without_cuda_is_a_usage_error_that_says_what_to_use(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    code, err = _main(capsys, "train", "--device", "cuda", "--out", str(tmp_path))
    assert code == 2, err
    assert "CUDA is not available" in err and "--device auto" in err and "--device cpu" in err
    code, err = _main(capsys, "train", "--device", "cuda:1", "--out", str(tmp_path))
    assert code == 2 and "CUDA is not available" in err, err
    assert not (tmp_path / "config.json").exists()  # refused before any setup


@pytest.mark.parametrize("value", ["gpu", "cuda:x", "mps", "", "cuda:"])
def test_an_unknown_device_is_refused_naming_the_flag(value):
    with pytest.raises(ValueError, match="--device: unknown device"):
        resolve_device(value)
    with pytest.raises(ValueError, match="--device"):
        TrainConfig(device=value).validate(check_steps=False)


def test_device_resolves_once_to_a_torch_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("CPU") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert TrainConfig(device="cpu").torch_device == torch.device("cpu")
    assert TrainConfig().device == "auto"


def test_device_changes_no_run_and_old_configs_load():
    assert "device" in RUN_INDEPENDENT and "device" in RESUMABLE_CHANGES
    a = dataclasses.asdict(TrainConfig(device="cpu"))
    b = dataclasses.asdict(TrainConfig(device="cuda:0"))
    assert config_differences(a, b) == {}
    old = dataclasses.asdict(TrainConfig(seed=3))
    del old["device"]
    cfg = TrainConfig.from_dict(old)
    assert cfg.device == "auto" and cfg.seed == 3


def test_make_agent_moves_the_agent_and_its_optimisers_from_outside():
    """``meta`` makes new parameter objects on ``Module.to`` (CUDA keeps them): the
    optimisers must follow either way."""
    from orca_torch.agents import make_agent
    from orca_torch.tasks import make_env

    env = make_env("door-close-v3", seed=0, pixels=False)
    try:
        agent = make_agent("sac", env, fast=True, hidden=16, device="meta")
    finally:
        env.close()
    params = {id(p) for p in agent.parameters()}
    held = [p for o in agent.optimizers.values() for g in o.param_groups for p in g["params"]]
    assert held and all(id(p) in params for p in held)
    assert {t.device.type for t in [*agent.parameters(), *agent.buffers()]} == {"meta"}
    bounds = [v for m in agent.modules() if getattr(m, "distribution_kwargs", None)
              for v in m.distribution_kwargs.values() if isinstance(v, torch.Tensor)]
    assert bounds and all(v.device.type == "meta" for v in bounds)
