"""Demos imported from a video (orca_torch.tasks.video, ``orca-torch demos import``): tiny
videos of a moving square written here as a GIF, an mp4 (when imageio has a video plugin)
and a folder of PNGs."""

from __future__ import annotations

import importlib.util
import warnings

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from orca_torch.tasks.demo import (
    VideoOnlyDemoError,
    check_demo,
    demo_meta,
    demo_states,
    is_video_only,
    load_demo,
    save_demo,
)
from orca_torch.tasks.misalign import misalign, pause
from orca_torch.tasks.video import import_video, resample_index

N, H, W = 8, 40, 48  # frames of 48x40: the centred 40x40 square is kept


def square_frames(n: int = N, h: int = H, w: int = W, side: int = 10) -> np.ndarray:
    """A yellow square moving from the top left to the bottom right on grey."""
    out = np.full((n, h, w, 3), 60, np.uint8)
    for i in range(n):
        x = 4 + i * (w - side - 8) // (n - 1)
        y = 6 + i * (h - side - 12) // (n - 1)
        out[i, y:y + side, x:x + side] = (250, 200, 20)
    return out


def crop(frames: np.ndarray) -> np.ndarray:
    left = (frames.shape[2] - frames.shape[1]) // 2
    return frames[:, :, left:left + frames.shape[1]]


@pytest.fixture
def gif(tmp_path):
    path = tmp_path / "square.gif"
    imageio.mimsave(path, list(square_frames()), duration=100, loop=0)  # 10 fps
    return path


@pytest.fixture
def folder(tmp_path):
    path = tmp_path / "frames"
    path.mkdir()
    frames = square_frames(n=11)
    for i, frame in enumerate(frames):  # f0 .. f10, not zero-padded
        imageio.imwrite(path / f"f{i}.png", frame)
    (path / "notes.txt").write_text("not a frame")
    return path


def _has_video_plugin() -> bool:
    return any(importlib.util.find_spec(m) is not None for m in ("imageio_ffmpeg", "av"))


def test_import_gif(gif):
    demo = import_video(gif, task="door-open-v3", size=H)
    check_demo(demo)
    assert demo.batch_size == (N,) and is_video_only(demo)
    assert set(demo.keys()) == {"pixels", "success", "index", "meta"}
    pixels = demo["pixels"]
    assert pixels.dtype == torch.uint8 and pixels.shape == (N, H, H, 3)
    np.testing.assert_array_equal(pixels.numpy(), crop(square_frames()))  # no resize at 40
    assert not demo["success"].any()
    assert torch.equal(demo["index"], torch.arange(N))
    assert demo_meta(demo) == {
        "task": "door-open-v3", "kind": "video", "source": str(gif.resolve()), "fps": 10.0,
        "source_fps": 10.0, "source_frames": N, "source_width": W, "source_height": H,
        "orientation": "upright", "orientation_detected": False,
    }
    small = import_video(gif, task="door-open-v3", size=16)
    assert small["pixels"].shape == (N, 16, 16, 3) and small["pixels"].dtype == torch.uint8


def test_import_gif_resampled_to_fps(gif):
    assert resample_index([0.1] * 8, 5.0).tolist() == [0, 2, 4, 6, 7]  # the last kept
    assert resample_index([0.1] * 4, 20.0).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    demo = import_video(gif, task="toy", size=16, fps=5)
    assert demo.batch_size == (5,) and demo_meta(demo)["fps"] == 5.0
    full = import_video(gif, task="toy", size=16)
    assert torch.equal(demo["pixels"], full["pixels"][[0, 2, 4, 6, 7]])


def test_import_folder_in_name_order(folder):
    demo = import_video(folder, task="toy", size=20)
    frames = square_frames(n=11)
    assert demo["pixels"].shape == (11, 20, 20, 3)
    # f10.png comes last: the square moves right frame after frame
    square = (demo["pixels"][..., 0] > 150).float()  # (11, 20, 20)
    cols = square.mul(torch.arange(20.0)).sum((1, 2)) / square.sum((1, 2))
    assert bool((cols.diff() > 0).all())
    meta = demo_meta(demo)
    assert meta["source_frames"] == 11 and (meta["source_width"], meta["source_height"]) == (W, H)
    assert "fps" not in meta and "source_fps" not in meta  # frames have no timing
    at = import_video(folder, task="toy", size=H, fps=12.5)
    assert at.batch_size == (11,) and demo_meta(at)["fps"] == 12.5  # recorded, not resampled
    np.testing.assert_array_equal(at["pixels"].numpy(), crop(frames))


def test_import_mp4(tmp_path):
    if not _has_video_plugin():
        pytest.skip("imageio has no video plugin here (pip install 'imageio[ffmpeg]' or "
                    "'imageio[pyav]'), so no mp4 can be written or read")
    path = tmp_path / "square.mp4"
    imageio.mimsave(path, list(square_frames(w=64, h=48)), fps=10, macro_block_size=16)
    demo = import_video(path, task="toy", size=24)
    assert demo["pixels"].shape == (N, 24, 24, 3) and demo["pixels"].dtype == torch.uint8
    meta = demo_meta(demo)
    assert meta["fps"] == 10.0 and (meta["source_width"], meta["source_height"]) == (64, 48)
    assert import_video(path, task="toy", size=24, fps=5).batch_size == (5,)


@pytest.mark.parametrize("name", ["video.pt", "video_dir"])
def test_round_trip_and_no_states(gif, tmp_path, name):
    demo = import_video(gif, task="toy", size=16)
    path = save_demo(demo, tmp_path / name)
    loaded = load_demo(path)
    for key in ("pixels", "success", "index"):
        assert torch.equal(loaded[key], demo[key]), key
    assert demo_meta(loaded) == demo_meta(demo) and "state" not in loaded.keys()
    assert (tmp_path / (name.split(".")[0] + ".preview.gif")).exists()
    with pytest.raises(VideoOnlyDemoError, match=r"--demo x is a video-only demo \(imported "
                       r"from '.*square\.gif'\).*no states"):
        check_demo(loaded, states=True, what="--demo x")
    with pytest.raises(VideoOnlyDemoError, match="video-only"):
        demo_states(loaded)


def test_misalign_and_pause_a_video_demo(gif):
    demo = import_video(gif, task="toy", size=16)
    out = misalign(demo, speed="fast", level=2, sections=2, num_changed=2, seed=0)
    assert out["index"].tolist() == [0, 4, 7]  # every 4th frame of each half, the last kept
    assert torch.equal(out["pixels"], demo["pixels"][out["index"]])
    assert demo_meta(out)["kind"] == "misaligned" and is_video_only(out)
    slow = misalign(demo, speed="slow", level=1, sections=1, seed=0)
    assert slow.batch_size == (2 * N,)
    held = pause(demo, at=3, length=4)
    assert held.batch_size == (N + 4,) and held["index"][3:8].tolist() == [3] * 5


def test_cli_import_misalign_show(gif, tmp_path, capsys):
    from orca_torch.cli import main

    out = tmp_path / "demos" / "video.pt"
    assert main(["demos", "import", str(gif), "--task", "door-open-v3", "--out", str(out),
                 "--size", "16", "--orientation", "upright"]) == 0
    text = capsys.readouterr().out
    assert f"{out}: 8 frames of 16x16, 10 fps" in text and "video-only demo" in text
    assert load_demo(out)["pixels"].shape == (N, 16, 16, 3)
    assert main(["demos", "misalign", str(out), "--speed", "fast", "--level", "2"]) == 0
    misaligned = out.with_name("video_fast2_s0.pt")
    assert misaligned.exists() and load_demo(misaligned).batch_size[0] < N
    assert main(["demos", "show", str(misaligned)]) == 0
    assert "no states (a video-only demo)" in capsys.readouterr().out
    frames = imageio.mimread(misaligned.with_name("video_fast2_s0.preview.gif"))
    assert len(frames) == load_demo(misaligned).batch_size[0]
    strip = tmp_path / "strip.png"
    assert main(["demos", "show", str(out), "--out", str(strip), "--frames", "4"]) == 0
    assert imageio.imread(strip).shape == (16, 64, 3)
    assert main(["demos", "import", str(gif), "--task", "toy", "--fps", "0"]) == 2
    assert "--fps must be > 0" in capsys.readouterr().err


def test_import_never_writes_over_the_source_video(gif, tmp_path, capsys, monkeypatch):
    from orca_torch.cli import main

    before = gif.read_bytes()
    out = gif.with_suffix(".pt")  # beside the video, of the same stem
    assert main(["demos", "import", str(gif), "--task", "toy", "--out", str(out),
                 "--size", "16", "--preview"]) == 0
    assert gif.read_bytes() == before
    assert f"preview: {gif.with_suffix('.preview.gif')}" in capsys.readouterr().out
    assert main(["demos", "import", str(gif), "--task", "toy", "--out", str(gif),
                 "--size", "16", "--overwrite"]) == 2
    assert "is the input" in capsys.readouterr().err and gif.read_bytes() == before
    stamp = out.read_bytes()
    assert main(["demos", "import", str(gif), "--task", "toy", "--out", str(out),
                 "--size", "8"]) == 2
    assert "exists: pass --overwrite" in capsys.readouterr().err and out.read_bytes() == stamp
    # a task name is a file name: a path there is refused before anything is written
    monkeypatch.chdir(tmp_path)
    assert main(["demos", "import", str(gif), "--task", "../../escaped", "--size", "8"]) == 2
    assert "--task must be a plain name" in capsys.readouterr().err
    assert not (tmp_path / "demos").exists() and not (tmp_path.parent / "escaped").exists()
    assert main(["demos", "import", str(gif), "--task", "toy", "--size", "8"]) == 0
    assert [p.name for p in (tmp_path / "demos").iterdir()] == ["toy_square.pt"]  # no preview


def test_import_errors(tmp_path, gif):
    with pytest.raises(FileNotFoundError, match=r"no video or frame folder at '.*missing\.mp4'"):
        import_video(tmp_path / "missing.mp4", task="toy")
    garbage = tmp_path / "garbage.gif"
    garbage.write_bytes(b"GIF89a not really")
    with pytest.raises(ValueError, match=r"cannot read '.*garbage\.gif' as a video"):
        import_video(garbage, task="toy")
    fake_mp4 = tmp_path / "fake.mp4"
    fake_mp4.write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match=r"cannot read '.*fake\.mp4' as a video"):
        import_video(fake_mp4, task="toy")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("no frames")
    with pytest.raises(ValueError, match=r"the folder '.*empty' holds no frames"):
        import_video(empty, task="toy")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    imageio.imwrite(mixed / "0.png", square_frames()[0])
    imageio.imwrite(mixed / "1.png", square_frames()[1][:, :40])
    with pytest.raises(ValueError, match=r"frames of different sizes in '.*mixed': "
                       r".*1\.png is 40x40, the first \(.*0\.png\) 48x40"):
        import_video(mixed, task="toy")
    one = tmp_path / "one.gif"
    imageio.mimsave(one, [square_frames()[0]], duration=100)
    with pytest.raises(ValueError, match=r"'.*one\.gif' has 1 frame; a demo needs at least 2"):
        import_video(one, task="toy")
    bad_png = tmp_path / "badpng"
    bad_png.mkdir()
    (bad_png / "0.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match=r"cannot read the frame '.*0\.png'"):
        import_video(bad_png, task="toy")
    with pytest.raises(ValueError, match="size must be an int >= 8"):
        import_video(gif, task="toy", size=4)
    with pytest.raises(ValueError, match="fps must be None or a number > 0"):
        import_video(gif, task="toy", fps=float("nan"))
    with pytest.raises(ValueError, match="task must be a non-empty string"):
        import_video(gif, task="")


def test_orca_from_the_package_resnet_prefers_the_video_in_order(gif):
    """Random ResNet-50 weights (no ImageNet weights here) on 32x32 frames: the moving
    square's frames in order get more ORCA reward than reversed, ending at the goal."""
    from orca_torch import SequenceReward
    from orca_torch.encoders import ResNetEncoder

    demo = import_video(gif, task="toy", size=32)
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # random weights: said, and meant here
        encoder = ResNetEncoder(weights=None, size=32)
    reward = SequenceReward("orca", demo["pixels"], encoder=encoder, metric="cosine")
    pixels = demo["pixels"]
    in_order, reversed_ = reward(pixels[None])[0], reward(pixels.flip(0)[None])[0]
    assert torch.isfinite(in_order).all() and torch.isfinite(reversed_).all()
    assert float(in_order.sum()) > float(reversed_.sum())
    assert int(in_order.argmax()) == N - 1  # the reward grows to the last frame


def test_frames_named_with_other_digits_sort_by_their_ascii_numbers(tmp_path):
    from orca_torch.tasks.video import read_frames

    folder = tmp_path / "frames"
    folder.mkdir()
    frames = square_frames(n=4)
    for name, frame in zip(["f10.png", "f2.png", "f²x.png", "f٣.png"], frames, strict=True):
        imageio.imwrite(folder / name, frame)  # a superscript and an Arabic-Indic digit
    got = read_frames(folder, size=H)[0].numpy()
    # f2 before f10 by number; the other names by their text, after the ASCII digits
    want = crop(frames[[1, 0, 2, 3]])
    assert got.shape == want.shape and np.abs(got.astype(int) - want).max() <= 2


def _rendered_demo_frames(task="door-close-v3", size=64):
    from orca_torch.tasks import collect_demo

    return collect_demo(task, seed=1000, pixels=True, size=size, shadows=False)


@pytest.mark.skipif(importlib.util.find_spec("metaworld") is None, reason="needs metaworld")
@pytest.mark.parametrize("turn", ["rotate180", "upright", "flip-vertical"])
def test_a_recording_of_any_orientation_is_turned_upright(tmp_path, turn, capsys):
    """A recording made as Metaworld renders its upside-down camera (rotated 180 degrees),
    or turned otherwise, is detected and imported the right way up: the frames equal the
    package's own demo's."""
    from orca_torch.cli import main
    from orca_torch.tasks.video import reorient

    try:
        demo = _rendered_demo_frames()
    except RuntimeError as err:
        pytest.skip(f"no offscreen rendering here: {err}")
    frames = demo["pixels"]
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(reorient(frames, turn).numpy()):
        imageio.imwrite(folder / f"f{i:03d}.png", frame)  # lossless: exact frames back
    out = tmp_path / "rec.pt"
    assert main(["demos", "import", str(folder), "--task", "door-close-v3", "--size", "64",
                 "--out", str(out)]) == 0
    assert f"{turn} (detected)" in capsys.readouterr().out
    got = load_demo(out)
    assert torch.equal(got["pixels"], frames)
    assert demo_meta(got)["orientation"] == turn
    assert main(["demos", "import", str(folder), "--task", "door-close-v3", "--size", "64",
                 "--out", str(tmp_path / "as_is.pt"), "--orientation", "upright"]) == 0
    assert torch.equal(load_demo(tmp_path / "as_is.pt")["pixels"], reorient(frames, turn))


@pytest.mark.skipif(importlib.util.find_spec("metaworld") is None, reason="needs metaworld")
def test_a_recording_that_matches_no_orientation_is_refused_with_the_way_out(gif):
    from orca_torch.tasks.video import import_video

    try:
        with pytest.raises(ValueError, match="cannot tell how the video is turned.*"
                                             "--orientation"):
            import_video(gif, task="door-close-v3", size=16, orientation="auto")
    except RuntimeError as err:
        pytest.skip(f"no offscreen rendering here: {err}")


def test_a_still_tail_is_counted_shown_and_trimmed_and_frames_can_be_cut(tmp_path, capsys):
    from orca_torch.cli import main
    from orca_torch.tasks.video import still_tail

    moving = square_frames(n=6)
    frames = np.concatenate([moving, np.repeat(moving[-1:], 4, axis=0)])  # 4 still copies
    frames[-2, 0, 0, 0] ^= 1  # a one-level flicker is still still
    assert still_tail(torch.from_numpy(frames)) == 5  # the last moving frame and the copies
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(frames):
        imageio.imwrite(folder / f"f{i:02d}.png", frame)
    out = tmp_path / "d.pt"
    assert main(["demos", "import", str(folder), "--task", "toy", "--size", "16", "--out",
                 str(out), "--trim-static"]) == 0
    assert "4 still frames dropped from the end" in capsys.readouterr().out
    demo = load_demo(out)
    assert demo.batch_size == (6,) and demo_meta(demo)["trimmed_still_frames"] == 4
    assert main(["demos", "show", str(out), "--out", str(tmp_path / "s.png")]) == 0
    assert "1 frame still at the end" in capsys.readouterr().out
    full = import_video(folder, task="toy", size=16)
    cut = import_video(folder, task="toy", size=16, start=2, end=-3)
    assert torch.equal(cut["pixels"], full["pixels"][2:-3])
    with pytest.raises(ValueError, match="keep 1 of the video's 10 frames"):
        import_video(folder, task="toy", size=16, start=9)
