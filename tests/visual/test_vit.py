"""Our DINOv2 ViT (ctl_data/visual/vit.py) against transformers': same weights from the same
seed, same bits out in fp32 and under bf16 autocast; and the backbone never imports
transformers (its import is the start-up cost the ViT of our own removes)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ctl_data.config import VisualConfig
from ctl_data.visual import backbone as bb
from ctl_data.visual.vit import DinoVit, random_init

ROOT = Path(__file__).resolve().parents[2]

# Small but complete: two blocks, two heads, a 5x5 position grid (interpolated for 56x84).
TINY_REG = bb.VitArch(hidden=32, layers=2, heads=2, registers=4, pos_grid=5)
TINY = bb.VitArch(hidden=32, layers=2, heads=2, registers=0, pos_grid=5)


def _hf_model(arch: bb.VitArch, seed: int, layerscale: float) -> torch.nn.Module:
    """transformers' own Dinov2(WithRegisters)Model of ``arch``, seeded like build_model."""
    transformers = pytest.importorskip("transformers")
    common = dict(layerscale_value=layerscale, hidden_size=arch.hidden,
                  num_hidden_layers=arch.layers, num_attention_heads=arch.heads, mlp_ratio=4,
                  patch_size=arch.patch, image_size=arch.patch * arch.pos_grid,
                  layer_norm_eps=1e-6, qkv_bias=True, use_swiglu_ffn=False)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        if arch.registers:
            cfg = transformers.Dinov2WithRegistersConfig(num_register_tokens=arch.registers,
                                                         **common)
            model = transformers.Dinov2WithRegistersModel(cfg)
        else:
            model = transformers.Dinov2Model(transformers.Dinov2Config(**common))
    return model.eval()


def _our_names(sd: dict[str, torch.Tensor], arch: bb.VitArch) -> dict[str, torch.Tensor]:
    """transformers' state dict under our names (the backbone's own key mapping)."""
    ours = set(bb.build_model(arch, seed=0).state_dict())
    return bb._to_model_names(sd, ours, {})


def _perturbed(model: torch.nn.Module, seed: int) -> dict[str, torch.Tensor]:
    """A state dict with non-trivial values everywhere (biases, norms, LayerScale)."""
    g = torch.Generator().manual_seed(seed)
    return {k: v + 0.05 * torch.randn(v.shape, generator=g)
            for k, v in model.state_dict().items()}


@pytest.mark.parametrize("arch", [TINY_REG, TINY], ids=["registers", "no-registers"])
@pytest.mark.parametrize("layerscale", [bb.RANDOM_LAYERSCALE, 1.0])
def test_random_init_is_transformers_draw_for_draw(arch: bb.VitArch, layerscale: float) -> None:
    ours = bb.build_model(arch, seed=7, layerscale=layerscale).state_dict()
    theirs = _our_names(_hf_model(arch, 7, layerscale).state_dict(), arch)
    assert set(theirs) - set(ours) == {"embeddings.mask_token"}  # training only, left out
    assert set(ours) <= set(theirs)
    for key, val in ours.items():
        assert torch.equal(val, theirs[key]), key
    # the caller's generator is untouched
    torch.manual_seed(1)
    before = torch.rand(3)
    torch.manual_seed(1)
    bb.build_model(arch, seed=7)
    assert torch.equal(torch.rand(3), before)


@pytest.mark.parametrize("arch", [TINY_REG, TINY], ids=["registers", "no-registers"])
@pytest.mark.parametrize("hw", [(56, 84), (70, 70)], ids=["interpolated", "native-grid"])
def test_forward_is_transformers_bit_for_bit(arch: bb.VitArch, hw: tuple[int, int]) -> None:
    hf = _hf_model(arch, 3, 1.0)
    sd = _perturbed(hf, 3)
    hf.load_state_dict(sd)
    ours = bb.build_model(arch, seed=0)
    ours.load_state_dict({k: v for k, v in _our_names(sd, arch).items()
                          if k != "embeddings.mask_token"})
    x = torch.randn(2, 3, *hw, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        assert torch.equal(ours(x), hf(pixel_values=x).last_hidden_state)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            a, b = ours(x), hf(pixel_values=x).last_hidden_state
    assert a.dtype == b.dtype
    assert torch.equal(a, b)


def test_bf16_weights_stored_once_are_autocasts_bits() -> None:
    """Backbone(bf16) keeps Linear/Conv2d weights in bfloat16: the same tokens as autocast
    casting fp32 weights on every call; LayerNorm and the embeddings stay float32."""
    cfg = VisualConfig(backbone="random-vit", image_size=(56, 84), batch_size=2,
                       precision="bf16")
    model = bb.build_model(TINY_REG, seed=0)
    ref = bb.build_model(TINY_REG, seed=0)
    back = bb.Backbone(model, TINY_REG, cfg, {})
    dtypes = {n: p.dtype for n, p in back.model.named_parameters()}
    assert dtypes["encoder.layer.0.attention.q_proj.weight"] == torch.bfloat16
    assert dtypes["embeddings.patch_embeddings.projection.weight"] == torch.bfloat16
    assert dtypes["encoder.layer.0.norm1.weight"] == torch.float32
    assert dtypes["encoder.layer.0.layer_scale1.lambda1"] == torch.float32
    assert dtypes["embeddings.position_embeddings"] == torch.float32
    imgs = [np.random.default_rng(i).integers(0, 256, (60, 90, 3), dtype=np.uint8)
            for i in range(3)]
    x = back.preprocess(imgs)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        want = ref(x)[:, 1 + TINY_REG.registers:].float()
    got = back.patch_tokens(imgs)
    np.testing.assert_array_equal(got, want.reshape(3, 4, 6, -1).numpy())


# Wide enough that the init's element-wise operators are parallel regions on several threads
# (torch splits work of more than 32768 elements): fc1 has 192 x 768 weights.
WIDE = bb.VitArch(hidden=192, layers=1, heads=3, registers=4, pos_grid=5)


def test_one_thread_init_and_cast_are_the_bits_of_several_threads() -> None:
    """build_model and the bfloat16 cast run on one thread (start-up cost, backbone.py): the
    same weights as the seeded init and the cast run directly on two threads, and the caller's
    thread count comes back."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(4)
            direct = DinoVit(**bb._dims(WIDE, bb.RANDOM_LAYERSCALE))
            random_init(direct, bb.RANDOM_LAYERSCALE)
        built = bb.build_model(WIDE, seed=4, layerscale=bb.RANDOM_LAYERSCALE)
        assert torch.get_num_threads() == 2
        for (key, a), (_, b) in zip(direct.state_dict().items(), built.state_dict().items(),
                                    strict=True):
            assert torch.equal(a, b), key
        cfg = VisualConfig(backbone="random-vit", image_size=(56, 84), precision="bf16",
                           num_threads=2)
        cast = bb.Backbone(built, WIDE, cfg, {}).model.state_dict()
        bb._weights_to_bf16(direct)  # on two threads
        for key, a in direct.state_dict().items():
            assert a.dtype == cast[key].dtype, key
            assert torch.equal(a, cast[key]), key
    finally:
        torch.set_num_threads(threads)


def test_weights_load_into_an_empty_model_without_an_init(tmp_path: Path) -> None:
    model = bb.empty_model(TINY_REG)
    assert all(p.is_meta for p in model.parameters())
    src = bb.build_model(TINY_REG, seed=5)
    meta_sd = bb.hf_to_meta(src.state_dict(), TINY_REG.layers)
    meta_sd["mask_token"] = torch.zeros(1, TINY_REG.hidden)  # Meta's checkpoints carry it
    torch.save(meta_sd, tmp_path / "w.pth")
    bb.load_weights(model, tmp_path / "w.pth", TINY_REG, "dinov2_vits14_reg")
    assert not any(p.is_meta for p in model.parameters())
    x = torch.randn(1, 3, 56, 84)
    with torch.inference_mode():
        assert torch.equal(model(x), src(x))


def test_backbone_does_not_import_transformers() -> None:
    code = ("import sys\n"
            "from ctl_data.config import VisualConfig\n"
            "from ctl_data.visual import FeatureExtractor, backbone as bb\n"
            "arch = bb.VitArch(hidden=32, layers=1, heads=2, registers=4, pos_grid=5)\n"
            "bb.ARCHITECTURES['random-vit'] = arch\n"
            "b = bb.Backbone.from_config(VisualConfig(backbone='random-vit', "
            "image_size=(56, 84)))\n"
            "import numpy as np\n"
            "b.patch_tokens([np.zeros((56, 84, 3), np.uint8)])\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] == 'transformers')\n"
            "print(bad[:3])\n"
            "sys.exit(1 if bad else 0)\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
