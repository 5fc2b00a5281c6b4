"""Backbone (random-vit, weight loading, Meta key map) and FeatureExtractor sampling."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from ctl_data.config import VisualConfig
from ctl_data.errors import ConfigError
from ctl_data.visual import FeatureExtractor, bilinear_sample
from ctl_data.visual import backbone as bb
from ctl_data.visual.encoder import fit_encoder

# A tiny ViT with the DINOv2 layout (patch 14 kept: image sizes are multiples of 14).
TINY_REG = bb.VitArch(hidden=24, layers=2, heads=2, registers=4, pos_grid=4)
TINY = bb.VitArch(hidden=24, layers=2, heads=2, registers=0, pos_grid=4)
SIZE = (56, 84)


@pytest.fixture
def tiny(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(bb.ARCHITECTURES, "random-vit", TINY_REG)
    monkeypatch.setitem(bb.ARCHITECTURES, "dinov2_vits14_reg", TINY_REG)
    monkeypatch.setitem(bb.ARCHITECTURES, "dinov2_vits14", TINY)


def _images(n: int, hw: tuple[int, int] = (60, 90), seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (*hw, 3), dtype=np.uint8) for _ in range(n)]


def _trained_model(arch: bb.VitArch, seed: int = 3) -> torch.nn.Module:
    """A random model with non-trivial values everywhere (layer scale, biases, norms)."""
    model = bb.build_model(arch, seed=seed)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return model


def test_random_vit_is_deterministic_and_shaped(tiny: None) -> None:
    cfg = VisualConfig(backbone="random-vit", image_size=SIZE, batch_size=2)
    imgs = _images(3)
    a = bb.Backbone.from_config(cfg).patch_tokens(imgs)
    b = bb.Backbone.from_config(cfg).patch_tokens(imgs)
    assert a.shape == (3, 4, 6, 24)
    assert a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    c = bb.Backbone.from_config(cfg.model_copy(update={"seed": 1})).patch_tokens(imgs)
    assert np.abs(a - c).max() > 1e-2
    meta = bb.Backbone.from_config(cfg).metadata
    assert meta["backbone"] == "random-vit"
    assert meta["random_init"] is True


@pytest.mark.parametrize(("layerscale", "local"), [(bb.RANDOM_LAYERSCALE, True), (1.0, False)])
def test_random_vit_tokens_describe_their_own_patch(monkeypatch: pytest.MonkeyPatch,
                                                    layerscale: float, local: bool) -> None:
    """random-vit's init keeps a token a function of its own patch (module doc of backbone).

    Repainting one 14 x 14 patch moves that patch's token; with LayerScale 1e-5 every other token
    moves less than 0.01 % as much. transformers' default LayerScale 1.0 (the counter-case) lets the
    attention carry the change across the image.
    """
    arch = bb.VitArch(hidden=48, layers=6, heads=4, registers=4, pos_grid=6)
    monkeypatch.setitem(bb.ARCHITECTURES, "random-vit", arch)
    monkeypatch.setattr(bb, "RANDOM_LAYERSCALE", layerscale)
    backbone = bb.Backbone.from_config(VisualConfig(backbone="random-vit", image_size=SIZE))
    img = _images(1, SIZE)[0]
    painted = img.copy()
    painted[:14, :14] = (250, 20, 20)
    a, b = backbone.patch_tokens([img, painted])
    delta = np.linalg.norm(a - b, axis=-1)  # (Hp, Wp)
    others = np.delete(delta.reshape(-1), 0)
    assert bool(others.max() / delta[0, 0] < 1e-4) is local


def test_full_vits14_reg_shape() -> None:
    """The real architecture: 384-d tokens, 4 registers and CLS dropped."""
    b = bb.Backbone.from_config(VisualConfig(backbone="random-vit", image_size=(28, 42)))
    assert sum(p.numel() for p in b.model.parameters()) > 21e6
    assert b.patch_tokens(_images(1, (30, 40)))[0].shape == (2, 3, 384)


def test_missing_weights_say_how_to_get_them() -> None:
    with pytest.raises(ConfigError, match=r"visual\.weights is not set.*"
                       r"facebook/dinov2-with-registers-small"):
        bb.Backbone.from_config(VisualConfig(backbone="dinov2_vits14_reg"))


def test_weights_path_that_does_not_exist(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"visual\.weights .*nope\.pth: no such file"):
        bb.Backbone.from_config(VisualConfig(weights=str(tmp_path / "nope.pth")))


@pytest.mark.parametrize(("arch_name", "arch"), [("dinov2_vits14_reg", TINY_REG),
                                            ("dinov2_vits14", TINY)])
def test_meta_pth_round_trip(tiny: None, tmp_path: Path, arch_name: str, arch: bb.VitArch
                             ) -> None:
    model = _trained_model(arch)
    meta_sd = bb.hf_to_meta(model.state_dict(), arch.layers)
    assert "blocks.1.attn.qkv.weight" in meta_sd
    assert "blocks.0.ls1.gamma" in meta_sd
    assert meta_sd["blocks.0.attn.qkv.weight"].shape == (3 * arch.hidden, arch.hidden)
    assert ("register_tokens" in meta_sd) == bool(arch.registers)
    assert not any(k.startswith(("encoder.", "embeddings.")) for k in meta_sd)
    pth = tmp_path / "official.pth"
    torch.save(meta_sd, pth)
    cfg = VisualConfig(backbone=arch_name, weights=str(pth), image_size=SIZE)
    loaded = bb.Backbone.from_config(cfg)
    assert loaded.metadata["random_init"] is False
    assert loaded.metadata["weights_sha256"]
    ref = bb.Backbone(model, arch, cfg, {})
    imgs = _images(2)
    np.testing.assert_array_equal(loaded.patch_tokens(imgs), ref.patch_tokens(imgs))


def test_hf_snapshot_folder_with_legacy_names(tiny: None, tmp_path: Path) -> None:
    model = _trained_model(TINY_REG)
    sd = {}
    for k, v in model.state_dict().items():  # hub snapshots use the transformers 4.x names
        for old, new in bb._LEGACY_TO_NEW:
            k = k.replace(new, old)
        sd[k] = v.contiguous()
    assert any("attention.attention.query" in k for k in sd)
    save_file(sd, str(tmp_path / "model.safetensors"))
    (tmp_path / "config.json").write_text(json.dumps(
        {"hidden_size": 24, "num_hidden_layers": 2, "num_register_tokens": 4}))
    cfg = VisualConfig(backbone="dinov2_vits14_reg", weights=str(tmp_path), image_size=SIZE)
    imgs = _images(1)
    np.testing.assert_array_equal(bb.Backbone.from_config(cfg).patch_tokens(imgs),
                                  bb.Backbone(model, TINY_REG, cfg, {}).patch_tokens(imgs))
    bad = VisualConfig(backbone="dinov2_vits14", weights=str(tmp_path), image_size=SIZE)
    with pytest.raises(ConfigError, match=r"config\.json: does not describe dinov2_vits14: "
                                          r"num_register_tokens=4 \(expected 0\)"):
        bb.Backbone.from_config(bad)


def test_wrong_tensor_shape_names_the_tensor(tiny: None, tmp_path: Path) -> None:
    meta_sd = bb.hf_to_meta(bb.build_model(TINY_REG).state_dict(), TINY_REG.layers)
    meta_sd["blocks.1.mlp.fc1.weight"] = torch.zeros(10, 24)
    torch.save(meta_sd, tmp_path / "w.pth")
    cfg = VisualConfig(weights=str(tmp_path / "w.pth"))
    with pytest.raises(ConfigError, match=r"tensor blocks\.1\.mlp\.fc1\.weight .*has shape "
                                          r"\(10, 24\), dinov2_vits14_reg expects \(96, 24\)"):
        bb.Backbone.from_config(cfg)


def test_missing_and_pickled_tensors_refused(tiny: None, tmp_path: Path) -> None:
    meta_sd = bb.hf_to_meta(bb.build_model(TINY_REG).state_dict(), TINY_REG.layers)
    del meta_sd["norm.weight"]
    torch.save(meta_sd, tmp_path / "short.pth")
    with pytest.raises(ConfigError, match=r"missing 1 tensors \(e\.g\. layernorm\.weight\)"):
        bb.Backbone.from_config(VisualConfig(weights=str(tmp_path / "short.pth")))
    torch.save({"cls_token": torch.zeros(1), "where": Path("/tmp")}, tmp_path / "obj.pth")
    with pytest.raises(ConfigError, match=r"weights_only=True"):
        bb.Backbone.from_config(VisualConfig(weights=str(tmp_path / "obj.pth")))


def test_bilinear_sample_by_hand() -> None:
    # 2x3 grid of one channel; image 28x42 -> each patch covers 14x14 original pixels.
    grid = np.array([[0.0, 1.0, 2.0], [10.0, 11.0, 12.0]], np.float32)[:, :, None]
    hw = (28, 42)
    # Patch centres are at original pixels (6.5 + 14 j, 6.5 + 14 i).
    u = np.array([6.5, 20.5, 13.5, 6.5, 0.0, 41.0, 27.5])
    v = np.array([6.5, 20.5, 13.5, 10.0, 0.0, 27.0, 6.5])
    # (13.5, 13.5): halfway in x between col 0 and 1, halfway in y: (0+1+10+11)/4 = 5.5
    # (6.5, 10.0): col 0, gy = 10.5 * 2/28 - 0.5 = 0.25 -> 0 + 0.25 * 10 = 2.5
    # border pixels clamp to the edge patches; (27.5, 6.5): gx = 28*3/42-0.5 = 1.5 -> 1.5
    want = np.array([0.0, 11.0, 5.5, 2.5, 0.0, 12.0, 1.5])
    got = bilinear_sample(grid, u, v, hw)
    assert got.shape == (7, 1)
    np.testing.assert_allclose(got[:, 0], want, atol=1e-6)
    # agrees with torch's bilinear up-sampling (align_corners=False) at pixel centres
    big = torch.nn.functional.interpolate(torch.from_numpy(grid[None, :, :, 0][None]),
                                          size=hw, mode="bilinear", align_corners=False)[0, 0]
    uu, vv = np.meshgrid(np.arange(42), np.arange(28))
    np.testing.assert_allclose(bilinear_sample(grid, uu.ravel(), vv.ravel(), hw)[:, 0],
                               big.numpy().ravel(), atol=1e-5)


def test_feature_extractor_end_to_end(tiny: None, tmp_path: Path) -> None:
    cfg = VisualConfig(backbone="random-vit", image_size=SIZE)
    with pytest.raises(ConfigError, match=r"visual\.encoder is not set.*ctl-train encoder"):
        FeatureExtractor.from_config(cfg)
    with pytest.raises(ConfigError, match=r"visual\.encoder .*missing: no such folder"):
        FeatureExtractor.from_config(cfg.model_copy(update={"encoder": str(tmp_path / "missing")}))
    backbone = bb.Backbone.from_config(cfg)
    tokens = backbone.patch_tokens(_images(4)).reshape(-1, 24)
    enc, _ = fit_encoder(tokens, 3, "pca")
    enc.save(tmp_path / "enc", {"backbone": dict(backbone.metadata)})
    fx = FeatureExtractor.from_config(cfg.model_copy(update={"encoder": str(tmp_path / "enc")}))
    assert fx.latent_dim == 3
    assert fx.metadata["random_init"] is True
    assert fx.metadata["encoder_sha256"]
    assert fx.metadata["image_size"] == [56, 84]
    imgs = _images(2, (36, 64))
    grids = fx.latent_grids(imgs)
    assert grids.shape == (2, 4, 6, 3)
    assert grids.dtype == np.float32
    lat = fx.sample(grids[0], np.array([0.0, 63.0]), np.array([0.0, 35.0]), (36, 64))
    np.testing.assert_allclose(lat, grids[0][[0, -1], [0, -1]], atol=1e-6)
    other = cfg.model_copy(update={"encoder": str(tmp_path / "enc"), "seed": 5})
    with pytest.raises(ConfigError, match=r"random-vit seed 0, the pipeline uses visual\.seed=5"):
        FeatureExtractor.from_config(other)
    wrong = cfg.model_copy(update={"encoder": str(tmp_path / "enc"), "latent_dim": 4})
    with pytest.raises(ConfigError, match=r"has 3 latent dimensions, visual\.latent_dim is 4"):
        FeatureExtractor.from_config(wrong)


CPUINFO = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f {extra}\nbugs\t\t: none\n"


def test_auto_precision_follows_the_cpu_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bb, "onednn_bf16", lambda: True)
    assert bb.resolve_precision("auto", CPUINFO.format(extra="amx_bf16 amx_tile"))[0] == "bf16"
    assert bb.resolve_precision("auto", CPUINFO.format(extra="avx512_bf16"))[0] == "bf16"
    p, why = bb.resolve_precision("auto", CPUINFO.format(extra="avx512_vnni"))
    assert (p, "lacks native bfloat16" in why) == ("fp32", True)
    monkeypatch.setattr(bb, "onednn_bf16", lambda: False)
    assert bb.resolve_precision("auto", CPUINFO.format(extra="amx_bf16"))[0] == "fp32"
    assert bb.resolve_precision("bf16", CPUINFO.format(extra=""))[0] == "bf16"  # as asked
    assert bb.resolve_precision("fp32", CPUINFO.format(extra="amx_bf16"))[0] == "fp32"
    with pytest.raises(ConfigError, match=r"visual\.precision 'fp16'"):
        bb.resolve_precision("fp16")
    with pytest.raises(ValueError, match="precision"):
        VisualConfig(precision="fp16")  # type: ignore[arg-type]


def test_bf16_tokens_are_close_to_fp32_and_recorded(tiny: None) -> None:
    cfg = VisualConfig(backbone="random-vit", image_size=SIZE, batch_size=2, precision="fp32")
    imgs = _images(3)
    b32 = bb.Backbone.from_config(cfg)
    b16 = bb.Backbone.from_config(cfg.model_copy(update={"precision": "bf16"}))
    a, b = b32.patch_tokens(imgs), b16.patch_tokens(imgs)
    assert b.dtype == np.float32
    assert b.shape == a.shape
    assert not np.array_equal(a, b)  # bfloat16 really ran
    cos = (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    assert cos.min() > 0.99
    np.testing.assert_array_equal(b, b16.patch_tokens(imgs))  # deterministic
    assert (b32.metadata["precision"], b16.metadata["precision"]) == ("fp32", "bf16")
    assert b16.metadata["precision_requested"] == "bf16"
    assert b16.metadata["random_init"] is True  # beside the init's provenance


def test_gridmaps_cache_key_follows_the_resolved_precision(monkeypatch: pytest.MonkeyPatch,
                                                            tmp_path: Path) -> None:
    """`auto` resolves per machine: the gridmaps key must change where it resolves otherwise."""
    from ctl_data.config import PipelineConfig
    from ctl_data.extract.cache import sections_hash
    from ctl_data.extract.products import BY_NAME

    enc, _ = fit_encoder(np.random.default_rng(0).normal(size=(64, 24)).astype(np.float32), 3,
                         "pca")
    enc.save(tmp_path / "enc", {"backbone": {"backbone": "random-vit", "seed": 0}})
    cfg = PipelineConfig().model_copy(update={"visual": VisualConfig(
        backbone="random-vit", precision="auto", encoder=str(tmp_path / "enc"))})
    view = BY_NAME["gridmaps"].view(cfg, {"elevation", "visual", "snapshots"})
    monkeypatch.setattr(bb, "resolve_precision", lambda p, c=None, device="cpu": ("bf16", "test"))
    with_bf16 = sections_hash(view)
    assert view.input_files()["precision"] == "bf16"
    monkeypatch.setattr(bb, "resolve_precision", lambda p, c=None, device="cpu": ("fp32", "test"))
    assert sections_hash(view) != with_bf16
    geometry = BY_NAME["gridmaps"].view(cfg, {"elevation", "snapshots"})
    assert geometry.input_files() == {}  # geometry only: no backbone, no torch import needed
