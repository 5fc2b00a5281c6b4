"""DINOv2 ViT-S/14 backbone: dense patch tokens of RGB images, with no network access.

Weights come from a local path (``visual.weights``): a Hugging Face snapshot folder
(``config.json`` + ``model.safetensors``, e.g. ``facebook/dinov2-with-registers-small``) or Meta's
official ``.pth`` (``dinov2_vits14_reg4_pretrain.pth``), whose keys are mapped here to the
``transformers`` names. ``visual.backbone: random-vit`` builds the same architecture with a
seeded random init instead; every output of it is marked ``random_init: true``.

The ViT is our own (:mod:`ctl_data.visual.vit`): ``transformers``' DINOv2 arithmetic, names and
random init, without importing ``transformers`` (seconds of start-up). A model for loaded
weights is built on the meta device, so no random init runs before the weights replace it.

The random init is the one DINOv2 training starts from: truncated-normal weights (std 0.02,
``transformers``' default) and LayerScale at 1e-5 (``RANDOM_LAYERSCALE``, the default
``init_values`` of DINOv2's LayerScale). With ``transformers``' own default, LayerScale 1.0,
twelve blocks of near-uniform random attention add the whole image's mean to every token, so a
patch's token describes the image more than the patch; at 1e-5 each token stays a (random,
fixed) function of its own patch, which is what a map of local features needs from a stand-in
backbone. The FLOPs are the same either way. Loaded weights bring their own LayerScale values.

The model config is built in code (never fetched from the hub), and the ``.pth`` is read with
``torch.load(weights_only=True)`` only, so a weight file can never run code.

Precision (``visual.precision``): ``fp32``, or ``bf16`` under ``torch.autocast`` (the matrix
products in bfloat16 on the CPU's AVX-512 BF16 / AMX units, LayerNorm, softmax and the output in
fp32; the Linear and Conv2d weights are stored in bfloat16 once, the same bits as autocast's
cast on every call); ``auto`` picks bf16 where the CPU has native bfloat16
(:func:`resolve_precision`). The precision used is part of the backbone's metadata, so every
output records it.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from ctl_data.atomic import file_sha256
from ctl_data.config import VisualConfig
from ctl_data.errors import ConfigError

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)

HOW_TO_GET_WEIGHTS = (
    "no weights can be downloaded at run time. On a machine with internet, download the Hugging "
    "Face snapshot facebook/dinov2-with-registers-small (for dinov2_vits14_reg) or "
    "facebook/dinov2-small (for dinov2_vits14), e.g. `huggingface-cli download "
    "facebook/dinov2-with-registers-small --local-dir dinov2-reg-small`, or Meta's "
    "dinov2_vits14_reg4_pretrain.pth, copy it here and set --set visual.weights=/path/to/it; "
    "or use --set visual.backbone=random-vit for a seeded random init (tests, demos)"
)


@dataclass(frozen=True)
class VitArch:
    """Shape of the ViT. ViT-S/14: 384 wide, 12 blocks, 6 heads, 37x37 position grid (518 px)."""

    hidden: int = 384
    layers: int = 12
    heads: int = 6
    patch: int = 14
    registers: int = 4
    pos_grid: int = 37


# Architecture per backbone id. Tests swap in a tiny one (monkeypatch.setitem) to stay fast.
ARCHITECTURES: dict[str, VitArch] = {
    "dinov2_vits14": VitArch(registers=0),
    "dinov2_vits14_reg": VitArch(registers=4),
    "random-vit": VitArch(registers=4),
}


RANDOM_LAYERSCALE = 1e-5  # LayerScale init of random-vit (DINOv2's training start; module doc)


def _dims(arch: VitArch, layerscale: float) -> dict[str, Any]:
    return dict(hidden=arch.hidden, layers=arch.layers, heads=arch.heads, patch=arch.patch,
                registers=arch.registers, pos_grid=arch.pos_grid, layerscale=layerscale)


def build_model(arch: VitArch, seed: int | None = None, layerscale: float = 1.0
                ) -> torch.nn.Module:
    """A DINOv2 ViT of ``arch`` (:class:`ctl_data.visual.vit.DinoVit`) in eval mode, with
    ``transformers``' random init seeded by ``seed`` (0 where None; the same weights, draw for
    draw) and LayerScale parameters at ``layerscale``. The caller's global RNG is untouched."""
    from ctl_data.visual.vit import DinoVit, random_init

    with torch.random.fork_rng(devices=[]), one_thread():
        torch.manual_seed(0 if seed is None else seed)
        model = DinoVit(**_dims(arch, layerscale))
        random_init(model, layerscale)
    return model.eval()


@contextmanager
def one_thread() -> Iterator[None]:
    """Run the block's torch operators on one intra-op thread, then restore the count.

    For the start-up's element-wise work (the random init, the bfloat16 cast): the random draws
    are serial anyway and the element-wise operators give the same bits on any thread count,
    but on two or more threads each small operator is a parallel region whose OpenMP workers
    spin at its barriers. On a busy machine that made the seeded init of ViT-S/14 cost about
    2.5 CPU-s instead of 0.3 (bench/README.md, extraction start-up)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def empty_model(arch: VitArch) -> torch.nn.Module:
    """The ViT of ``arch`` on the meta device: shapes only, no init, for :func:`load_weights`."""
    from ctl_data.visual.vit import DinoVit

    with torch.device("meta"):
        model = DinoVit(**_dims(arch, 1.0))
    return model.eval()


# -- weight files ------------------------------------------------------------------------------

# Legacy transformers (4.x, and the hub snapshots) -> the attention names of transformers 5.x.
_LEGACY_TO_NEW = [
    ("attention.attention.query.", "attention.q_proj."),
    ("attention.attention.key.", "attention.k_proj."),
    ("attention.attention.value.", "attention.v_proj."),
    ("attention.output.dense.", "attention.o_proj."),
]


def _to_model_names(sd: dict[str, torch.Tensor], model_keys: set[str],
                    origin: dict[str, str]) -> dict[str, torch.Tensor]:
    """Rename legacy/new transformers keys to whichever spelling the installed model uses."""
    out = {}
    for key, val in sd.items():
        k = key
        for prefix in ("dinov2_with_registers.", "dinov2."):
            if k.startswith(prefix):
                k = k[len(prefix):]
        if k not in model_keys:
            for old, new in _LEGACY_TO_NEW:
                for a, b in ((old, new), (new, old)):
                    if a in k and k.replace(a, b) in model_keys:
                        k = k.replace(a, b)
        out[k] = val
        origin[k] = origin.get(key, key)
    return out


def meta_to_hf(sd: dict[str, torch.Tensor], hidden: int,
               origin: dict[str, str] | None = None) -> dict[str, torch.Tensor]:
    """Meta's official DINOv2 state dict -> legacy transformers names (qkv split into q, k, v).

    ``origin`` (if given) is filled with new name -> Meta name, for error messages.
    """
    top = {
        "cls_token": "embeddings.cls_token",
        "mask_token": "embeddings.mask_token",
        "pos_embed": "embeddings.position_embeddings",
        "register_tokens": "embeddings.register_tokens",
        "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
        "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
        "norm.weight": "layernorm.weight",
        "norm.bias": "layernorm.bias",
    }
    block_parts = {
        "norm1": "norm1", "norm2": "norm2", "mlp.fc1": "mlp.fc1", "mlp.fc2": "mlp.fc2",
        "attn.proj": "attention.output.dense",
    }
    out: dict[str, torch.Tensor] = {}
    origin = {} if origin is None else origin
    for key, val in sd.items():
        if key in top:
            out[top[key]] = val
            origin[top[key]] = key
            continue
        # blocks.N.rest, or blocks.CHUNK.N.rest (checkpoints saved with block_chunks > 0)
        m = re.fullmatch(r"blocks\.(?:\d+\.)?(\d+)\.(.+)", key)
        if m is None:
            out[key] = val  # unknown: reported as unexpected by the loader
            origin[key] = key
            continue
        i, rest = m.group(1), m.group(2)
        pre = f"encoder.layer.{i}."
        if rest in ("ls1.gamma", "ls2.gamma"):
            out[pre + f"layer_scale{rest[2]}.lambda1"] = val
            origin[pre + f"layer_scale{rest[2]}.lambda1"] = key
        elif rest.startswith("attn.qkv."):
            kind = rest.rsplit(".", 1)[1]  # weight | bias
            if val.shape[0] != 3 * hidden:
                raise ConfigError(f"tensor {key}: shape {tuple(val.shape)}, expected first "
                                  f"dimension {3 * hidden} (q, k, v of width {hidden})")
            for j, name in enumerate(("query", "key", "value")):
                out[pre + f"attention.attention.{name}.{kind}"] = val[j * hidden:(j + 1) * hidden]
                origin[pre + f"attention.attention.{name}.{kind}"] = key
        else:
            base, _, kind = rest.rpartition(".")
            out[pre + f"{block_parts.get(base, base)}.{kind}"] = val
            origin[pre + f"{block_parts.get(base, base)}.{kind}"] = key
    return out


def hf_to_meta(sd: dict[str, torch.Tensor], layers: int) -> dict[str, torch.Tensor]:
    """A transformers state dict -> Meta's official key layout (for tests and export)."""
    legacy = {}
    for key, val in sd.items():
        k = key
        for old, new in _LEGACY_TO_NEW:
            k = k.replace(new, old)
        legacy[k] = val
    top = {
        "embeddings.cls_token": "cls_token",
        "embeddings.mask_token": "mask_token",
        "embeddings.position_embeddings": "pos_embed",
        "embeddings.register_tokens": "register_tokens",
        "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
        "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
        "layernorm.weight": "norm.weight",
        "layernorm.bias": "norm.bias",
    }
    out = {top[k]: v for k, v in legacy.items() if k in top}
    for i in range(layers):
        p, q = f"encoder.layer.{i}.", f"blocks.{i}."
        for kind in ("weight", "bias"):
            out[q + f"attn.qkv.{kind}"] = torch.cat(
                [legacy[p + f"attention.attention.{n}.{kind}"] for n in ("query", "key", "value")]
            )
            for a, b in (("norm1", "norm1"), ("norm2", "norm2"), ("mlp.fc1", "mlp.fc1"),
                         ("mlp.fc2", "mlp.fc2"), ("attention.output.dense", "attn.proj")):
                out[q + f"{b}.{kind}"] = legacy[p + f"{a}.{kind}"]
        out[q + "ls1.gamma"] = legacy[p + "layer_scale1.lambda1"]
        out[q + "ls2.gamma"] = legacy[p + "layer_scale2.lambda1"]
    return out


def _read_pth(path: Path) -> dict[str, torch.Tensor]:
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # UnpicklingError for non-tensor objects, OSError, zip errors
        raise ConfigError(f"visual.weights {path}: not a plain tensor checkpoint (read with "
                          f"weights_only=True, arbitrary pickled objects are refused): "
                          f"{str(err).splitlines()[0] if str(err) else type(err).__name__}"
                          ) from err
    for wrapper in ("teacher", "model", "state_dict"):
        if isinstance(obj, dict) and isinstance(obj.get(wrapper), dict):
            obj = obj[wrapper]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ConfigError(f"visual.weights {path}: expected a state dict of tensors")
    sd = {}
    for k, v in obj.items():
        for prefix in ("module.", "backbone."):
            if k.startswith(prefix):
                k = k[len(prefix):]
        sd[k] = v
    return sd


def _read_snapshot(folder: Path, arch: VitArch, backbone: str) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    files = sorted(folder.glob("*.safetensors"))
    if not files:
        raise ConfigError(f"visual.weights {folder}: folder has no *.safetensors file "
                          f"(expected a Hugging Face snapshot: config.json + model.safetensors)")
    cfg_file = folder / "config.json"
    if cfg_file.exists():
        try:
            hf = json.loads(cfg_file.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ConfigError(f"visual.weights {cfg_file}: cannot read: {err}") from err
        want = {"hidden_size": arch.hidden, "num_hidden_layers": arch.layers,
                "num_attention_heads": arch.heads, "patch_size": arch.patch}
        regs = int(hf.get("num_register_tokens", 0) or 0)
        bad = [f"{k}={hf[k]} (expected {v})" for k, v in want.items() if k in hf and hf[k] != v]
        if regs != arch.registers:
            bad.append(f"num_register_tokens={regs} (expected {arch.registers})")
        if bad:
            raise ConfigError(f"visual.weights {cfg_file}: does not describe {backbone}: "
                              f"{', '.join(bad)}; check visual.backbone")
    sd: dict[str, torch.Tensor] = {}
    for f in files:
        try:
            sd.update(load_file(str(f)))
        except Exception as err:
            raise ConfigError(f"visual.weights {f}: cannot read safetensors: {err}") from err
    return sd


def load_weights(model: torch.nn.Module, path: Path, arch: VitArch, backbone: str) -> None:
    """Load a snapshot folder or Meta .pth into ``model``; shape and key mismatches are errors."""
    if not path.exists():
        raise ConfigError(f"visual.weights {path}: no such file or folder; {HOW_TO_GET_WEIGHTS}")
    origin: dict[str, str] = {}
    if path.is_dir():
        sd = _read_snapshot(path, arch, backbone)
    elif path.suffix == ".safetensors":
        sd = _load_one(path)
    else:
        sd = _read_pth(path)
        if any(k.startswith("blocks.") for k in sd):
            sd = meta_to_hf(sd, arch.hidden, origin)
    own = model.state_dict()
    sd = _to_model_names(sd, set(own), origin)
    sd.pop("embeddings.mask_token", None)  # masked-image training only; the ViT has none
    for key, val in sd.items():
        if key in own and tuple(val.shape) != tuple(own[key].shape):
            name = origin.get(key, key)
            name = name if name == key else f"{name} (-> {key})"
            raise ConfigError(f"visual.weights {path}: tensor {name} has shape "
                              f"{tuple(val.shape)}, {backbone} expects {tuple(own[key].shape)}")
    unexpected = sorted(set(sd) - set(own))
    missing = sorted(set(own) - set(sd))
    if unexpected or missing:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} tensors (e.g. {', '.join(missing[:3])})")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} (e.g. {', '.join(unexpected[:3])})")
        raise ConfigError(f"visual.weights {path}: not a {backbone} checkpoint: "
                          f"{'; '.join(parts)}")
    # assign: the model may be on the meta device (empty_model), its tensors become these
    model.load_state_dict({k: v.to(own[k].dtype).contiguous() for k, v in sd.items()},
                          assign=True)


def _load_one(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except Exception as err:
        raise ConfigError(f"visual.weights {path}: cannot read safetensors: {err}") from err


# -- arithmetic precision ----------------------------------------------------------------------

# CPU flags of native bfloat16 arithmetic (/proc/cpuinfo): AVX-512 BF16 dot products, AMX tiles.
BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")


def cpu_bf16_flags(cpuinfo: str | None = None) -> list[str]:
    """The native-bfloat16 flags this CPU reports (empty where none, or no /proc/cpuinfo)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return []
    flags: set[str] = set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[-1].split())
            break
    return [f for f in BF16_CPU_FLAGS if f in flags]


def onednn_bf16() -> bool:
    """Whether torch's oneDNN (mkldnn) build runs bfloat16 kernels."""
    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return bool(torch.backends.mkldnn.is_available()) and bool(check is not None and check())


def resolve_precision(requested: str, cpuinfo: str | None = None, device: str = "cpu"
                      ) -> tuple[str, str]:
    """``visual.precision`` -> (``fp32`` | ``bf16``, why). ``auto`` is bf16 only where the CPU
    does bfloat16 natively (oneDNN emulates it elsewhere, slower than fp32) and torch's oneDNN
    build has bf16 kernels; the backbone runs on the CPU, so no GPU is consulted."""
    if requested in ("fp32", "bf16"):
        return requested, "set in the config"
    if requested != "auto":
        raise ConfigError(f"visual.precision {requested!r}: expected fp32, bf16 or auto")
    if device == "cuda":
        ok = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
        return ("bf16", "auto: the GPU supports bfloat16") if ok else (
            "fp32", "auto: no GPU with bfloat16")
    flags = cpu_bf16_flags(cpuinfo)
    if flags and onednn_bf16():
        return "bf16", f"auto: CPU has {', '.join(flags)}"
    return "fp32", ("auto: CPU lacks native bfloat16 (no avx512_bf16 / amx_bf16)" if not flags
                    else "auto: torch's oneDNN has no bf16 kernels")


def _weights_to_bf16(model: torch.nn.Module) -> None:
    """Store the weights autocast would cast to bfloat16 (those of Linear and Conv2d) in
    bfloat16 once. Autocast casts them on every call otherwise, and a tensor already in the
    target dtype is not cast, so the arithmetic is the same bits, with one cast fewer per
    layer and call. LayerNorm, LayerScale and the embeddings stay float32, as autocast keeps
    them."""
    for mod in model.modules():
        if isinstance(mod, (torch.nn.Linear, torch.nn.Conv2d)):
            mod.to(torch.bfloat16)


# -- the backbone ------------------------------------------------------------------------------

class Backbone:
    """A frozen ViT giving dense patch tokens ``(B, H/14, W/14, D)`` for RGB uint8 images."""

    def __init__(self, model: torch.nn.Module, arch: VitArch, cfg: VisualConfig,
                 metadata: dict[str, Any]) -> None:
        self.model = model
        self.arch = arch
        self.image_size = tuple(cfg.image_size)
        self.batch_size = cfg.batch_size
        self.num_threads = cfg.num_threads
        self.precision, why = resolve_precision(cfg.precision, device=cfg.device)
        self.metadata = {**metadata, "precision": self.precision,
                         "precision_requested": cfg.precision, "precision_why": why}
        self.device = torch.device(cfg.device)
        self.model.to(self.device)
        if self.precision == "bf16":  # in place: the model given is the backbone's from here
            with one_thread():
                _weights_to_bf16(self.model)
        torch.set_num_threads(cfg.num_threads)

    @property
    def token_dim(self) -> int:
        return self.arch.hidden

    @property
    def grid_hw(self) -> tuple[int, int]:
        return self.image_size[0] // self.arch.patch, self.image_size[1] // self.arch.patch

    @classmethod
    def from_config(cls, cfg: VisualConfig) -> Backbone:
        """Build the backbone of ``cfg``; :class:`ConfigError` if its weights are not there."""
        arch = ARCHITECTURES[cfg.backbone]
        if cfg.backbone == "random-vit":
            model = build_model(arch, seed=cfg.seed, layerscale=RANDOM_LAYERSCALE)
            meta = {"backbone": "random-vit", "random_init": True, "seed": cfg.seed,
                    "init": f"trunc-normal std 0.02, LayerScale {RANDOM_LAYERSCALE:g}",
                    "weights": None, "weights_sha256": None}
        else:
            if cfg.weights is None:
                raise ConfigError(f"visual.weights is not set for visual.backbone="
                                  f"{cfg.backbone}; {HOW_TO_GET_WEIGHTS}")
            path = Path(cfg.weights).expanduser()
            model = empty_model(arch)
            load_weights(model, path, arch, cfg.backbone)
            files = [path] if path.is_file() else sorted(path.glob("*.safetensors"))
            digest = file_sha256(files[0]) if len(files) == 1 else hashlib.sha256(
                "".join(file_sha256(f) for f in files).encode()).hexdigest()
            meta = {"backbone": cfg.backbone, "random_init": False, "seed": None,
                    "weights": str(path), "weights_sha256": digest}
        meta["image_size"] = list(cfg.image_size)
        meta["token_dim"] = arch.hidden
        return cls(model, arch, cfg, meta)

    def preprocess(self, images: list[np.ndarray]) -> torch.Tensor:
        """RGB uint8 (H, W, 3) images -> normalised (B, 3, h, w) float tensor at image_size."""
        h, w = self.image_size
        batch = np.empty((len(images), h, w, 3), dtype=np.float32)
        for i, img in enumerate(images):
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise ValueError(f"image {i}: expected (H, W, 3) uint8 RGB, got "
                                 f"{img.shape} {img.dtype}")
            shrink = img.shape[0] > h or img.shape[1] > w
            res = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink
                             else cv2.INTER_LINEAR)
            batch[i] = res
        # float32 throughout (the constants are float32; a Python float does not promote)
        norm: np.ndarray = (batch / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
        return torch.from_numpy(norm).permute(0, 3, 1, 2).contiguous()

    def patch_tokens(self, images: list[np.ndarray]) -> np.ndarray:
        """Dense patch tokens (B, Hp, Wp, D) float32, CLS and register tokens dropped."""
        hp, wp = self.grid_hw
        out = np.empty((len(images), hp, wp, self.arch.hidden), dtype=np.float32)
        skip = 1 + self.arch.registers
        if torch.get_num_threads() != self.num_threads:
            torch.set_num_threads(self.num_threads)
        bf16 = self.precision == "bf16"
        with torch.inference_mode(), torch.autocast(self.device.type, dtype=torch.bfloat16,
                                                    enabled=bf16):
            for s in range(0, len(images), self.batch_size):
                x = self.preprocess(images[s:s + self.batch_size])
                seq = self.model(x.to(self.device))[:, skip:]
                out[s:s + len(x)] = seq.reshape(len(x), hp, wp, -1).float().cpu().numpy()
        return out
