"""Demo TensorDicts: building, saving, loading, videos, and the ``demos`` CLI."""

from __future__ import annotations

import argparse

import imageio.v2 as imageio
import pytest
import torch

from orca_torch.tasks import (
    demo_meta,
    load_demo,
    make_demo,
    misalign,
    save_demo,
    write_strip,
    write_video,
)


def _pixel_demo(n=12):
    g = torch.Generator().manual_seed(0)
    success = torch.arange(n) >= n // 2
    return make_demo(
        torch.randn(n, 5, generator=g),
        success=success,
        action=torch.randn(n, 4, generator=g),
        pixels=torch.randint(0, 256, (n, 16, 16, 3), generator=g, dtype=torch.uint8),
        meta={"task": "toy", "seed": 3, "horizon": 20, "fps": 10.0, "camera": None},
    )


@pytest.mark.parametrize("name", ["demo.pt", "demo_dir"])
def test_save_load_round_trip(tmp_path, name):
    demo = misalign(_pixel_demo(), speed="slow", level=1, seed=0)
    path = save_demo(demo, tmp_path / name)
    loaded = load_demo(path)
    for key in ("state", "success", "action", "pixels", "index"):
        assert torch.equal(loaded[key], demo[key]), key
    assert demo_meta(loaded) == demo_meta(demo)
    assert demo_meta(loaded)["kind"] == "misaligned"
    assert (tmp_path / (name.split(".")[0] + ".gif")).exists()


def test_pt_files_load_without_pickle(tmp_path):
    save_demo(_pixel_demo(), tmp_path / "d.pt", video=False)
    payload = torch.load(tmp_path / "d.pt", weights_only=True)
    assert payload["format"] == "orca_torch.demo/1" and payload["meta"]["seed"] == 3
    assert not (tmp_path / "d.gif").exists()


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no demo at"):
        load_demo(tmp_path / "missing.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="is not an orca_torch demo"):
        load_demo(tmp_path / "other.pt")


def test_make_demo_validates():
    with pytest.raises(ValueError, match=r"state must have shape \(N, S\)"):
        make_demo(torch.zeros(3), success=torch.zeros(3))
    with pytest.raises(ValueError, match=r"success must have shape \(3,\)"):
        make_demo(torch.zeros(3, 2), success=torch.zeros(4))
    with pytest.raises(ValueError, match=r"pixels must be uint8 of shape \(3, H, W, 3\)"):
        make_demo(torch.zeros(3, 2), success=torch.zeros(3), pixels=torch.zeros(3, 4, 4, 3))
    with pytest.raises(ValueError, match="at least one frame"):
        make_demo(torch.zeros(0, 2), success=torch.zeros(0))


def test_video_and_strip(tmp_path):
    demo = _pixel_demo(n=6)
    gif = imageio.mimread(write_video(demo, tmp_path / "v.gif"))
    assert len(gif) == 6 and gif[0].shape[:2] == (16, 16)
    strip = imageio.imread(write_strip(demo, tmp_path / "s.png", num_frames=3))
    assert strip.shape == (16, 48, 3)
    assert (strip[:, :16] == demo["pixels"][0].numpy()).all()
    no_frames = demo.exclude("pixels")
    with pytest.raises(ValueError, match="this demo has no frames"):
        write_strip(no_frames, tmp_path / "x.png")


def _cli(argv):
    from orca_torch.tasks.cli import register

    parser = argparse.ArgumentParser(prog="orca-torch")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_collect_misalign_show(tmp_path, capsys):
    out = tmp_path / "demos"
    assert _cli(["demos", "collect", "--task", "humanoid-bow", "--out", str(out)]) == 0
    path = out / "humanoid-bow_seed0.pt"
    assert load_demo(path).batch_size[0] > 10
    assert _cli(["demos", "misalign", str(path), "--speed", "fast", "--level", "2",
                 "--seed", "1"]) == 0
    fast = load_demo(out / "humanoid-bow_seed0_fast2_s1.pt")
    assert demo_meta(fast)["speed"] == "fast" and fast.batch_size[0] < 44
    assert _cli(["demos", "misalign", str(path), "--pause-at", "3", "--pause-length", "5",
                 "--out", str(out / "p.pt")]) == 0
    assert load_demo(out / "p.pt").batch_size[0] == load_demo(path).batch_size[0] + 5
    assert _cli(["demos", "show", str(path)]) == 0
    assert "no frames stored" in capsys.readouterr().out
    pixel_path = save_demo(_pixel_demo(), tmp_path / "pix.pt", video=False)
    assert _cli(["demos", "show", str(pixel_path), "--out", str(tmp_path / "strip.png")]) == 0
    assert imageio.imread(tmp_path / "strip.png").shape[0] == 16
    assert _cli(["demos", "show", str(pixel_path)]) == 0
    assert (tmp_path / "pix.gif").exists()


def test_show_of_a_demo_without_frames_plots_its_states(tmp_path, capsys):
    """``demos show`` of a state-only demo writes a plot of its states (not nothing, with
    exit 0); a video of it is refused, saying how to get frames."""
    pytest.importorskip("matplotlib")
    from orca_torch.cli import main

    g = torch.Generator().manual_seed(0)
    demo = make_demo(torch.randn(30, 39, generator=g), success=torch.arange(30) >= 20,
                     meta={"task": "door-close-v3", "suite": "metaworld"})
    path = save_demo(demo, tmp_path / "state.pt", video=False)
    assert _cli(["demos", "show", str(path)]) == 0
    default = tmp_path / "state_states.png"
    assert f"wrote a plot of the states over time to {default}" in capsys.readouterr().out
    assert imageio.imread(default).ndim == 3
    assert _cli(["demos", "show", str(path), "--out", str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").stat().st_size > 0
    assert main(["demos", "show", str(path), "--out", str(tmp_path / "s.gif")]) == 2
    err = capsys.readouterr().err
    assert "the demo has no frames (collected without --pixels)" in err
    assert "orca-torch demos collect --pixels" in err and "--out NAME.png" in err
    assert not (tmp_path / "s.gif").exists() and len(err.strip().splitlines()) <= 2


def test_cli_rejects_bad_choices():
    with pytest.raises(SystemExit):
        _cli(["demos", "misalign", "x.pt", "--speed", "faster"])
