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
    assert (tmp_path / (name.split(".")[0] + ".preview.gif")).exists()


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


def test_cli_collect_says_it_stopped_at_success(tmp_path, capsys):
    """A Metaworld demo stops once success has held (the protocol's trim): the bar ends at
    the steps taken, saying why, and the line says how many frames were kept of how many."""
    pytest.importorskip("metaworld")
    out = tmp_path / "demos"
    assert _cli(["demos", "collect", "--task", "door-close-v3", "--out", str(out)]) == 0
    from orca_torch.tasks.metaworld import success_hold_steps

    demo = load_demo(out / "door-close-v3_seed0.pt")
    frames, hold = demo.batch_size[0], success_hold_steps(125)
    first = int(demo.get("success").float().argmax())
    assert frames < 126 and frames - first == hold
    captured = capsys.readouterr()
    assert f"{frames - 1}/{frames - 1}" in captured.err  # not "45/125"
    assert f"stopped at success (held {hold} steps)" in captured.err
    assert (f"stopped at success: {frames} frames kept of a full episode's 126 (first "
            f"success at frame {first}, held {hold} steps: the protocol's trim)"
            ) in captured.out + captured.err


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
    assert (tmp_path / "pix.preview.gif").exists()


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


# ----------------------------------------------------------------- outputs never clobber inputs
def test_the_preview_gif_never_takes_the_name_of_a_source_gif(tmp_path):
    src = tmp_path / "clip.gif"
    imageio.mimsave(src, [f.numpy() for f in _pixel_demo()["pixels"]], duration=100, loop=0)
    before = src.read_bytes()
    save_demo(_pixel_demo(), tmp_path / "clip.pt", inputs=[src])
    assert src.read_bytes() == before  # the preview went to clip.preview.gif
    assert (tmp_path / "clip.preview.gif").exists()
    with pytest.raises(FileExistsError, match="is the input"):
        save_demo(_pixel_demo(), src.with_name("clip.gif.pt").with_suffix(""), inputs=[src],
                  video=False, overwrite=True)
    assert src.read_bytes() == before


@pytest.mark.parametrize("name", ["d.pt", "d_dir"])
def test_an_existing_demo_is_refused_unless_overwrite_is_given(tmp_path, name):
    first, second = _pixel_demo(12), _pixel_demo(7)
    path = save_demo(first, tmp_path / name, video=False)
    with pytest.raises(FileExistsError, match="exists: pass --overwrite"):
        save_demo(second, path, video=False)
    assert load_demo(path).batch_size[0] == 12  # untouched
    save_demo(second, path, video=False, overwrite=True)
    assert load_demo(path).batch_size[0] == 7
    assert [p.name for p in tmp_path.iterdir()] == [name]  # no temporary left beside it


def test_a_failed_save_leaves_the_old_demo_whole(tmp_path, monkeypatch):
    path = save_demo(_pixel_demo(12), tmp_path / "d.pt", video=False)
    before = path.read_bytes()

    def broken_save(obj, f, *a, **k):
        f.write(b"half a file")
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="could not write"):
        save_demo(_pixel_demo(7), path, video=False, overwrite=True)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["d.pt"]


def test_misalign_refuses_to_write_over_its_input_or_an_existing_output(tmp_path, capsys):
    from orca_torch.cli import main

    src = save_demo(_pixel_demo(), tmp_path / "d.pt", video=False)
    before = src.read_bytes()
    assert main(["demos", "misalign", str(src), "--out", str(src), "--overwrite"]) == 2
    assert "is the input" in capsys.readouterr().err and src.read_bytes() == before
    assert main(["demos", "misalign", str(src), "--level", "2"]) == 0
    out = tmp_path / "d_fast2_s0.pt"
    stamp = out.read_bytes()
    assert main(["demos", "misalign", str(src), "--level", "2"]) == 2
    assert "exists: pass --overwrite" in capsys.readouterr().err
    assert out.read_bytes() == stamp
    assert main(["demos", "misalign", str(src), "--level", "2", "--overwrite"]) == 0


def test_show_writes_its_preview_under_a_name_of_its_own(tmp_path, capsys):
    from orca_torch.cli import main

    src = save_demo(_pixel_demo(), tmp_path / "d.pt", video=False)
    (tmp_path / "d.gif").write_bytes(b"the user's own file")
    assert main(["demos", "show", str(src)]) == 0
    assert (tmp_path / "d.gif").read_bytes() == b"the user's own file"
    assert (tmp_path / "d.preview.gif").exists()
    assert main(["demos", "show", str(src)]) == 2  # it exists now
    assert "exists: pass --overwrite" in capsys.readouterr().err


# ----------------------------------------------------------------- demo folders run no code
def test_a_demo_folder_with_a_pickle_is_refused_without_unpickling_it(tmp_path):
    import json
    import pickle

    from orca_torch.fileio import UnsafeFileError

    path = save_demo(_pixel_demo(), tmp_path / "d_dir", video=False)
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (marker.touch, ())

    # a non-tensor entry whose value is pickled: tensordict's loader would unpickle it
    entry = path / "meta" / "fps"
    meta = json.loads((entry / "meta.json").read_text())
    del meta["data"]
    (entry / "meta.json").write_text(json.dumps(meta))
    (entry / "other.pickle").write_bytes(pickle.dumps(Payload()))
    with pytest.raises(UnsafeFileError,
                       match=r"holds pickled data \(\['meta/fps/other.pickle'\]\)"):
        load_demo(path)
    assert not marker.exists()


@pytest.mark.parametrize("edit, match", [
    (lambda m: m.update(_type="<class 'os._wrap_close'>"), "not a TensorDict"),
    (lambda m: m.update(evil={"device": "cpu", "shape": [12], "dtype": "torch.int64"}),
     "'evil', which is not one of a demo's tensors"),
    (lambda m: m["state"].update(dtype="torch.int32"), "'state' is recorded as"),
    (lambda m: m["state"].update(shape=[12, 6]), "state.memmap is 240 bytes"),
])
def test_a_demo_folder_of_another_shape_is_refused_by_name(tmp_path, edit, match):
    import json

    path = save_demo(_pixel_demo(), tmp_path / "d_dir", video=False)
    meta = json.loads((path / "meta.json").read_text())
    edit(meta)
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=match):
        load_demo(path)


def test_an_output_folder_that_holds_the_input_or_other_files_is_refused(tmp_path, capsys):
    from orca_torch.cli import main

    folder = tmp_path / "demos"
    src = save_demo(_pixel_demo(), folder / "a.pt", video=False)
    (folder / "keep.txt").write_text("x")
    assert main(["demos", "misalign", str(src), "--out", str(folder), "--overwrite"]) == 2
    assert "holds the input" in capsys.readouterr().err
    assert sorted(p.name for p in folder.iterdir()) == ["a.pt", "keep.txt"]
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("y")
    with pytest.raises(FileExistsError, match="is not a saved demo folder"):
        save_demo(_pixel_demo(), other, video=False, overwrite=True)
    assert (other / "notes.txt").read_text() == "y"


def test_a_pt_demo_that_would_run_code_is_refused_as_such(tmp_path):
    import pickle

    from orca_torch.fileio import UnsafeFileError

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (marker.touch, ())

    path = tmp_path / "d.pt"
    torch.save({"format": "orca_torch.demo/1", "x": Payload()}, path, pickle_module=pickle)
    with pytest.raises(UnsafeFileError, match="would run when the file is loaded") as caught:
        load_demo(path)
    assert "weights_only" not in str(caught.value) and not marker.exists()
