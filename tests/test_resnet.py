"""The package's ResNet-50: torchvision's state_dict names and shapes (checked without
torchvision), weight files, and ResNetEncoder on it (tiny frames)."""

from __future__ import annotations

import sys
import warnings

import pytest
import torch
import torch.nn.functional as F

from orca_torch.encoders import ResNetEncoder
from orca_torch.resnet import ResNet50, WeightsFileError, resnet50_state_keys

MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def _expected_keys() -> list[str]:
    """torchvision's resnet50().state_dict() names, written out from the architecture."""
    bn = ["weight", "bias", "running_mean", "running_var", "num_batches_tracked"]
    keys = ["conv1.weight"] + [f"bn1.{k}" for k in bn]
    for layer, blocks in zip((1, 2, 3, 4), (3, 4, 6, 3), strict=True):
        for b in range(blocks):
            for i in (1, 2, 3):
                keys.append(f"layer{layer}.{b}.conv{i}.weight")
                keys += [f"layer{layer}.{b}.bn{i}.{k}" for k in bn]
            if b == 0:
                keys.append(f"layer{layer}.0.downsample.0.weight")
                keys += [f"layer{layer}.0.downsample.1.{k}" for k in bn]
    return keys + ["fc.weight", "fc.bias"]


KNOWN = {  # a hand-written sample of torchvision's resnet50 keys and their shapes
    "conv1.weight": (64, 3, 7, 7),
    "bn1.running_var": (64,),
    "bn1.num_batches_tracked": (),
    "layer1.0.conv1.weight": (64, 64, 1, 1),
    "layer1.0.conv3.weight": (256, 64, 1, 1),
    "layer1.0.downsample.0.weight": (256, 64, 1, 1),
    "layer1.0.downsample.1.running_mean": (256,),
    "layer1.2.bn3.bias": (256,),
    "layer2.0.conv2.weight": (128, 128, 3, 3),
    "layer2.3.conv1.weight": (128, 512, 1, 1),
    "layer3.0.downsample.0.weight": (1024, 512, 1, 1),
    "layer3.5.bn2.weight": (256,),
    "layer4.0.conv1.weight": (512, 1024, 1, 1),
    "layer4.2.conv3.weight": (2048, 512, 1, 1),
    "layer4.2.bn3.running_var": (2048,),
    "fc.weight": (1000, 2048),
    "fc.bias": (1000,),
}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return ResNet50().eval()


@pytest.fixture(scope="module")
def weights_file(model, tmp_path_factory):
    path = tmp_path_factory.mktemp("weights") / "resnet50-test.pth"
    torch.save(model.state_dict(), path)
    return path


def _reference(model, frames_chw, size):
    x = F.interpolate(frames_chw, size=(size, size), mode="bilinear", align_corners=False,
                      antialias=True)
    with torch.no_grad():
        return model.features((x - MEAN) / STD).flatten(1)


def _quiet(**kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return ResNetEncoder(**kwargs)


def test_state_dict_keys_are_torchvision_resnet50s(model):
    keys = list(model.state_dict())
    assert len(keys) == 320
    assert keys == _expected_keys() == resnet50_state_keys()
    assert set(KNOWN) <= set(keys)
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert {k: shapes[k] for k in KNOWN} == KNOWN
    assert sum(p.numel() for p in model.parameters()) == 25_557_032  # torchvision's count
    assert list(ResNet50(num_classes=None).state_dict()) == resnet50_state_keys(head=False)


def test_stride_on_the_3x3_convolution(model):
    """v1.5, as torchvision: a downsampling block strides on conv2, not conv1."""
    assert model.layer2[0].conv1.stride == (1, 1) and model.layer2[0].conv2.stride == (2, 2)
    assert model.layer2[0].downsample[0].stride == (2, 2)
    assert model.layer1[0].conv2.stride == (1, 1)


def test_torchvision_file_loads_unchanged(model, weights_file):
    fresh = ResNet50()
    fresh.load_state_dict(torch.load(weights_file, weights_only=True))  # strict
    x = torch.randn(1, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(fresh.eval()(x), model(x), rtol=0, atol=0)
        assert model(x).shape == (1, 1000)


def test_encoder_from_weights_file_matches_the_model(model, weights_file):
    enc = ResNetEncoder(weights=weights_file, size=32, batch_size=2)
    assert enc.weights == str(weights_file)
    frames = torch.rand(2, 3, 20, 24)
    out = enc(frames)
    assert out.shape == (2, 2048)  # 32x32 -> (2048, 1, 1)
    torch.testing.assert_close(out, _reference(model, frames, 32), rtol=0, atol=0)
    # the encoder's own state_dict, saved, loads as well
    path = weights_file.with_name("encoder.pt")
    torch.save(enc.state_dict(), path)
    torch.testing.assert_close(ResNetEncoder(weights=path, size=32)(frames), out)
    # and so does the nn.Sequential trunk earlier versions kept (indices for names)
    index = {"conv1": "0", "bn1": "1", "layer1": "4", "layer2": "5", "layer3": "6",
             "layer4": "7"}
    old = {index[k.split(".", 1)[0]] + "." + k.split(".", 1)[1]: v
           for k, v in model.state_dict().items() if not k.startswith("fc.")}
    torch.save(old, path)
    torch.testing.assert_close(ResNetEncoder(weights=path, size=32)(frames), out)


def test_paper_output_at_224(weights_file):
    enc = ResNetEncoder(weights=weights_file)
    frame = torch.randint(0, 256, (1, 40, 40, 3), dtype=torch.uint8)
    out = enc(frame)
    assert out.shape == (1, 2048 * 7 * 7) and torch.isfinite(out).all()
    assert not out.requires_grad and not enc.backbone.training


def test_uint8_and_float_frames_agree_and_batches_do_not_matter(weights_file):
    enc = ResNetEncoder(weights=weights_file, size=32, batch_size=2)
    hwc = torch.randint(0, 256, (2, 3, 16, 16, 3), dtype=torch.uint8)
    out = enc(hwc)
    assert out.shape == (2, 3, 2048)
    chw = hwc.permute(0, 1, 4, 2, 3).float() / 255
    torch.testing.assert_close(enc(chw), out)
    enc.batch_size = 1  # other batches: the same up to float rounding
    torch.testing.assert_close(enc(hwc), out, rtol=1e-4, atol=1e-4)
    pooled = ResNetEncoder(weights=weights_file, size=64, pool=True)(hwc[0, :1])
    assert pooled.shape == (1, 2048)


def test_random_weights_warn_and_need_no_torchvision(monkeypatch):
    monkeypatch.setitem(sys.modules, "torchvision", None)  # `import torchvision` fails
    with pytest.warns(UserWarning, match="random weights.*not the paper's"):
        enc = ResNetEncoder(weights=None, size=32)
    assert torch.isfinite(enc(torch.rand(1, 3, 8, 8))).all()


def _save_changed(state, path, **changes):
    state = dict(state)
    for old, new in changes.items():
        if isinstance(new, str):
            state[new] = state.pop(old)
        else:
            state[old] = new
    torch.save(state, path)
    return path


def test_bad_weights_files_name_the_file_and_key(model, weights_file, tmp_path):
    state = model.state_dict()
    renamed = _save_changed(state, tmp_path / "keys.pth",
                            **{"layer2.1.conv1.weight": "layer2.1.convX.weight"})
    with pytest.raises(WeightsFileError, match=r"keys\.pth.*missing key 'layer2\.1\.conv1\."
                       r"weight'.*unexpected key 'layer2\.1\.convX\.weight'"):
        ResNetEncoder(weights=renamed)
    shaped = _save_changed(state, tmp_path / "shape.pth",
                           **{"conv1.weight": torch.zeros(64, 3, 3, 3)})
    with pytest.raises(WeightsFileError, match=r"shape\.pth.*'conv1\.weight' has shape "
                       r"\(64, 3, 3, 3\), the model expects \(64, 3, 7, 7\)"):
        ResNetEncoder(weights=shaped)
    nan = _save_changed(state, tmp_path / "nan.pth",
                        **{"layer3.0.bn1.weight": torch.full((256,), float("nan"))})
    with pytest.raises(WeightsFileError, match=r"nan\.pth.*'layer3\.0\.bn1\.weight'.*non-finite"):
        ResNetEncoder(weights=nan)
    ints = _save_changed(state, tmp_path / "ints.pth",
                         **{"layer1.0.conv2.weight": torch.ones(64, 64, 3, 3, dtype=torch.int64)})
    with pytest.raises(WeightsFileError, match=r"ints\.pth.*'layer1\.0\.conv2\.weight' holds "
                       r"torch\.int64 values where the model's weights are torch\.float32"):
        ResNetEncoder(weights=ints)
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes(weights_file.read_bytes()[:100_000])
    with pytest.raises(WeightsFileError, match=r"truncated\.pth.*truncated, damaged or not a"
                       ) as caught:
        ResNetEncoder(weights=truncated)
    assert "weights_only" not in str(caught.value)  # torch's advice to run the file's code
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a torch file, a few bytes of text")
    with pytest.raises(WeightsFileError, match=r"garbage\.pth.*holds more than data") as caught:
        ResNetEncoder(weights=garbage)
    assert "weights_only" not in str(caught.value) and "trusted" not in str(caught.value)
    other = tmp_path / "other.pth"
    torch.save([1, 2], other)
    with pytest.raises(WeightsFileError, match=r"other\.pth.*holds no state_dict"):
        ResNetEncoder(weights=other)
    with pytest.raises(ValueError, match=r"a local file or one of.*'nope\.pth' \(no such file\)"):
        ResNetEncoder(weights="nope.pth")
    # strict as well for the model itself
    with pytest.raises(WeightsFileError, match="missing key 'fc.weight'"):
        from orca_torch.resnet import load_resnet_weights

        load_resnet_weights(ResNet50(), _save_changed(state, tmp_path / "nofc.pth",
                                                     **{"fc.weight": "head.weight"}))


def test_named_weights_come_from_the_hub_cache(weights_file, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.hub, "_hub_dir", str(tmp_path / "hub"))

    def no_network(url, dst, **kwargs):
        raise ConnectionError("no network in this test")

    monkeypatch.setattr(torch.hub, "download_url_to_file", no_network)
    with pytest.raises(OSError, match=r"resnet50-11ad3fa6\.pth.*could not be downloaded.*"
                       r"weights=PATH"):
        ResNetEncoder()  # "DEFAULT": IMAGENET1K_V2
    cached = tmp_path / "hub" / "checkpoints" / "resnet50-11ad3fa6.pth"
    cached.parent.mkdir(parents=True, exist_ok=True)
    cached.symlink_to(weights_file)
    enc = ResNetEncoder(size=32)
    assert enc.weights == str(cached)
    frames = torch.rand(1, 3, 8, 8)
    torch.testing.assert_close(enc(frames), ResNetEncoder(weights_file, size=32)(frames))


def test_moves_with_the_module():
    enc = _quiet(weights=None, size=32).double()
    frames = torch.randint(0, 256, (1, 8, 8, 3), dtype=torch.uint8)
    assert enc(frames).dtype == torch.float64
    if torch.cuda.is_available():  # pragma: no cover - no GPU here
        out = _quiet(weights=None, size=32).cuda()(frames)
        assert out.device.type == "cuda"


# ------------------------------------------------------------------ one loader: load_encoder
def test_load_encoder_takes_every_kind_of_encoder_through_one_call(weights_file, tmp_path):
    import hashlib

    from orca_torch.encoder_files import load_encoder
    from orca_torch.encoders import ScriptedEncoder
    from orca_torch.frame_cnn import TrainedFrameEncoder, train_frame_encoder

    frames = torch.randint(0, 256, (3, 40, 40, 3), dtype=torch.uint8)
    # torchvision-format weights: the package's ResNet-50
    enc = load_encoder(weights_file, size=32)
    assert isinstance(enc, ResNetEncoder) and enc.encoder_source["kind"] == "resnet50-file"
    digest = hashlib.sha256(weights_file.read_bytes()).hexdigest()
    assert enc.encoder_source["sha256"] == digest
    torch.testing.assert_close(enc(frames), ResNetEncoder(weights_file, size=32)(frames))
    # a trained encoder
    eps = [torch.randint(0, 256, (8, 32, 32, 3), dtype=torch.uint8) for _ in range(2)]
    trained = train_frame_encoder(eps, size=32, steps=2, episodes_per_batch=2,
                                  frames_per_episode=2, progress=False)
    got = load_encoder(trained.save(tmp_path / "enc.pt"))
    assert isinstance(got, TrainedFrameEncoder) and got.encoder_source["kind"] == "trained"
    torch.testing.assert_close(got(frames), trained(frames), rtol=0, atol=0)
    # TorchScript: float (M, 3, H, W) frames in [0, 1] at the size asked
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 2, 8, stride=8), torch.nn.Flatten())
    torch.jit.save(torch.jit.script(net), tmp_path / "enc.ts")
    scripted = load_encoder(tmp_path / "enc.ts", size=16)
    assert isinstance(scripted, ScriptedEncoder)
    want = net(F.interpolate(frames.permute(0, 3, 1, 2).float() / 255, size=(16, 16),
                             mode="bilinear", align_corners=False, antialias=True))
    torch.testing.assert_close(scripted(frames), want.detach())
    # errors say what came and what is taken
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ValueError, match="holds a list, not an encoder"):
        load_encoder(tmp_path / "list.pt")
    with pytest.raises(FileNotFoundError, match="no such file, and not one of"):
        load_encoder(tmp_path / "nope.pt")
    with pytest.warns(UserWarning, match="random weights"):
        assert load_encoder("resnet50:random", size=32).encoder_source["kind"] == (
            "resnet50-random")


def test_weights_by_url_come_through_torch_hub_with_their_hash_checked(weights_file, tmp_path,
                                                                       monkeypatch):
    import hashlib

    from orca_torch.encoder_files import load_encoder

    monkeypatch.setattr(torch.hub, "_hub_dir", str(tmp_path / "hub"))
    digest = hashlib.sha256(weights_file.read_bytes()).hexdigest()
    good = tmp_path / "srv" / f"resnet50-{digest[:8]}.pth"
    good.parent.mkdir()
    good.write_bytes(weights_file.read_bytes())
    enc = load_encoder(good.as_uri(), size=32)
    cached = tmp_path / "hub" / "checkpoints" / good.name
    assert cached.is_file() and enc.weights == str(cached)
    assert enc.encoder_source["sha256"] == digest
    bad = good.with_name("resnet50-deadbeef.pth")
    bad.write_bytes(weights_file.read_bytes())
    with pytest.raises(OSError, match="could not fetch it into torch's hub cache"):
        load_encoder(bad.as_uri())
    assert not (tmp_path / "hub" / "checkpoints" / bad.name).exists()


def test_a_scriptmodule_works_as_an_encoder_and_as_a_backbone(tmp_path):
    from orca_torch import ORCAReward

    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 8, stride=8), torch.nn.Flatten())
    torch.jit.save(torch.jit.script(net), tmp_path / "enc.ts")
    demo = torch.randint(0, 256, (6, 32, 32, 3), dtype=torch.uint8)
    reward = ORCAReward(demo, encoder=torch.jit.load(str(tmp_path / "enc.ts")), metric="cosine")
    assert reward(demo[None]).shape == (1, 6)  # uint8 HWC frames reach it as float CHW
    backbone = torch.jit.load(str(tmp_path / "enc.ts"))
    enc = ResNetEncoder(backbone=backbone, size=32, normalize=False)
    assert not any(p.requires_grad for p in backbone.parameters())
    assert enc(demo).shape == (6, 64)
