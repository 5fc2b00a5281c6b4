"""Latent encoder: dense patch tokens (D = 384) -> p latent dimensions (method.md section 2).

Two methods, as in the released code:

- ``ae``: an autoencoder D -> 60 -> 40 -> p (LeakyReLU; decoder mirrored), trained by MSE
  reconstruction of z-score normalised tokens. Only the encoder half is used downstream.
- ``pca``: the first p principal components of the z-scored tokens.

On disk an encoder is a folder: ``encoder.safetensors`` (tensors only, no pickle) and
``encoder.json`` (method, normalisation, backbone it was trained on, bags, loss curve,
reconstruction error, sha256 of the safetensors file). ``encoder.json`` is written last, so a
folder without it is an unfinished encoder.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from ctl_data.atomic import atomic_folder, atomic_write_json, file_sha256
from ctl_data.errors import CheckpointError, ConfigError
from ctl_data.versions import FORMATS, check_format

FORMAT_VERSION = FORMATS["encoder"].current
WEIGHTS_FILE = "encoder.safetensors"
META_FILE = "encoder.json"
HIDDEN = (60, 40)
Method = Literal["ae", "pca"]


def autoencoder(token_dim: int, p: int) -> tuple[nn.Sequential, nn.Sequential]:
    """Encoder D -> 60 -> 40 -> p and the mirrored decoder p -> 40 -> 60 -> D."""
    h1, h2 = HIDDEN
    enc = nn.Sequential(nn.Linear(token_dim, h1), nn.LeakyReLU(), nn.Linear(h1, h2),
                        nn.LeakyReLU(), nn.Linear(h2, p))
    dec = nn.Sequential(nn.Linear(p, h2), nn.LeakyReLU(), nn.Linear(h2, h1), nn.LeakyReLU(),
                        nn.Linear(h1, token_dim))
    return enc, dec


@dataclass
class TrainResult:
    """What training reports: held-out reconstruction error in z-space and the loss curve."""

    mse: float  # mean squared error of z-scored tokens on the held-out split
    variance_explained: float  # 1 - SSE / SST on the held-out split
    loss_curve: list[float] = field(default_factory=list)  # training MSE per epoch
    n_train: int = 0
    n_val: int = 0


class LatentEncoder:
    """A trained token -> latent map with its normalisation. Inference in numpy float32."""

    def __init__(self, method: Method, mean: np.ndarray, std: np.ndarray, p: int,
                 enc: nn.Sequential | None = None, dec: nn.Sequential | None = None,
                 components: np.ndarray | None = None, metadata: dict[str, Any] | None = None):
        self.method = method
        self.mean = mean.astype(np.float32)
        self.std = std.astype(np.float32)
        self.latent_dim = p
        self.enc = enc.eval() if enc is not None else None
        self.dec = dec.eval() if dec is not None else None
        self.components = None if components is None else components.astype(np.float32)
        self.metadata: dict[str, Any] = metadata or {}

    @property
    def token_dim(self) -> int:
        return int(self.mean.shape[0])

    def normalise(self, tokens: np.ndarray) -> np.ndarray:
        return (tokens - self.mean) / self.std

    def encode(self, tokens: np.ndarray) -> np.ndarray:
        """(..., D) tokens -> (..., p) latents, float32."""
        shape = tokens.shape[:-1]
        z = self.normalise(tokens.reshape(-1, self.token_dim).astype(np.float32))
        if self.method == "pca":
            assert self.components is not None
            lat = z @ self.components.T
        else:
            assert self.enc is not None
            with torch.inference_mode():
                lat = self.enc(torch.from_numpy(np.ascontiguousarray(z))).numpy()
        return lat.reshape(*shape, self.latent_dim).astype(np.float32, copy=False)

    def reconstruct_z(self, z: np.ndarray) -> np.ndarray:
        """z-scored tokens (N, D) -> their reconstruction through the p-dim bottleneck."""
        if self.method == "pca":
            assert self.components is not None
            return (z @ self.components.T) @ self.components
        assert self.enc is not None
        assert self.dec is not None
        with torch.inference_mode():
            return self.dec(self.enc(torch.from_numpy(z))).numpy()

    # -- persistence -----------------------------------------------------------------------
    def tensors(self) -> dict[str, torch.Tensor]:
        out = {"mean": torch.from_numpy(self.mean), "std": torch.from_numpy(self.std)}
        if self.method == "pca":
            assert self.components is not None
            out["components"] = torch.from_numpy(self.components)
        else:
            assert self.enc is not None
            assert self.dec is not None
            out.update({f"encoder.{k}": v for k, v in self.enc.state_dict().items()})
            out.update({f"decoder.{k}": v for k, v in self.dec.state_dict().items()})
        return {k: v.detach().contiguous() for k, v in out.items()}

    def save(self, folder: Path, extra: dict[str, Any], overwrite: bool = False) -> Path:
        """Write the folder atomically (temporary sibling, then rename); refuse to overwrite."""
        from safetensors.torch import save_file

        folder = Path(folder)
        if folder.exists() and not overwrite:
            raise ConfigError(f"encoder {folder} exists; pass --overwrite to replace it")
        with atomic_folder(folder) as tmp:
            save_file(self.tensors(), str(tmp / WEIGHTS_FILE))
            meta = {
                "format_version": FORMAT_VERSION,
                "method": self.method,
                "token_dim": self.token_dim,
                "latent_dim": self.latent_dim,
                "hidden": list(HIDDEN) if self.method == "ae" else None,
                "normalisation": {"mean": self.mean.tolist(), "std": self.std.tolist()},
                **extra,
                "weights_sha256": file_sha256(tmp / WEIGHTS_FILE),
            }
            atomic_write_json(tmp / META_FILE, meta)
        self.metadata = meta
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> LatentEncoder:
        """Read an encoder folder, checking the weights hash recorded in its JSON."""
        from safetensors.torch import load_file

        folder = Path(folder).expanduser()
        if folder.is_file() and folder.name in (WEIGHTS_FILE, META_FILE):
            folder = folder.parent
        meta_path, w_path = folder / META_FILE, folder / WEIGHTS_FILE
        if not folder.is_dir():
            raise ConfigError(f"visual.encoder {folder}: no such folder; train one with "
                              f"`ctl-train encoder --pipeline P --out {folder} BAG...`")
        if not meta_path.exists() or not w_path.exists():
            raise CheckpointError(f"visual.encoder {folder}: needs {META_FILE} and {WEIGHTS_FILE}"
                                  f" (unfinished or not an encoder folder); retrain it")
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise CheckpointError(f"visual.encoder {meta_path}: cannot read: {err}") from err
        check_format("encoder", meta.get("format_version", 0), f"visual.encoder {meta_path}")
        digest = file_sha256(w_path)
        if digest != meta.get("weights_sha256"):
            raise CheckpointError(f"visual.encoder {w_path}: sha256 {digest[:12]}... does not "
                                  f"match {META_FILE} ({str(meta.get('weights_sha256'))[:12]}...)"
                                  f"; the file was changed or is corrupt")
        try:
            t = {k: v.numpy() for k, v in load_file(str(w_path)).items()}
        except Exception as err:
            raise CheckpointError(f"visual.encoder {w_path}: cannot read: {err}") from err
        d, p, method = int(meta["token_dim"]), int(meta["latent_dim"]), meta["method"]
        if method == "pca":
            return cls("pca", t["mean"], t["std"], p, components=t["components"], metadata=meta)
        enc, dec = autoencoder(d, p)
        try:
            enc.load_state_dict({k[8:]: torch.from_numpy(v) for k, v in t.items()
                                 if k.startswith("encoder.")})
            dec.load_state_dict({k[8:]: torch.from_numpy(v) for k, v in t.items()
                                 if k.startswith("decoder.")})
        except RuntimeError as err:
            raise CheckpointError(f"visual.encoder {w_path}: tensors do not fit a {d} -> "
                                  f"{p} autoencoder: {str(err).splitlines()[0]}") from err
        return cls("ae", t["mean"], t["std"], p, enc=enc, dec=dec, metadata=meta)


def _split(n: int, val_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    perm = rng.permutation(n)
    n_val = max(1, int(round(n * val_fraction))) if n > 1 else 0
    return perm[n_val:], perm[:n_val]


def _errors(enc: LatentEncoder, z_val: np.ndarray) -> tuple[float, float]:
    rec = enc.reconstruct_z(z_val)
    sse = float(((rec - z_val) ** 2).sum())
    sst = float(((z_val - z_val.mean(axis=0)) ** 2).sum())
    return sse / z_val.size, 1.0 - sse / max(sst, 1e-12)


def fit_encoder(tokens: np.ndarray, p: int, method: Method = "ae", *, seed: int = 0,
                epochs: int = 30, batch_size: int = 512, lr: float = 1e-3,
                val_fraction: float = 0.1) -> tuple[LatentEncoder, TrainResult]:
    """Fit an encoder on (N, D) tokens; deterministic given ``seed``."""
    tokens = np.asarray(tokens, dtype=np.float32)
    if tokens.ndim != 2 or len(tokens) < 4:
        raise ConfigError(f"encoder training needs at least 4 tokens of shape (N, D), got "
                          f"{tokens.shape}")
    rng = np.random.default_rng(seed)
    tr, va = _split(len(tokens), val_fraction, rng)
    mean = tokens[tr].mean(axis=0)
    std = tokens[tr].std(axis=0) + 1e-6
    z = (tokens - mean) / std
    z_tr, z_va = z[tr], z[va] if len(va) else z[tr]
    if method == "pca":
        _, _, vt = np.linalg.svd(z_tr - z_tr.mean(axis=0), full_matrices=False)
        comps = vt[:p]
        # fix the sign so the result does not depend on the LAPACK build
        comps = comps * np.sign(comps[np.arange(len(comps)), np.abs(comps).argmax(axis=1)])[:, None]
        enc = LatentEncoder("pca", mean, std, p, components=comps)
        mse, ve = _errors(enc, z_va)
        return enc, TrainResult(mse, ve, [], len(tr), len(va))
    if method != "ae":
        raise ConfigError(f"encoder method {method!r}: expected ae or pca")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        e, d = autoencoder(tokens.shape[1], p)
        params = list(e.parameters()) + list(d.parameters())
        opt = torch.optim.Adam(params, lr=lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
        zt = torch.from_numpy(np.ascontiguousarray(z_tr))
        curve = []
        for _ in range(epochs):
            order = torch.from_numpy(rng.permutation(len(zt)))
            total = 0.0
            for s in range(0, len(zt), batch_size):
                xb = zt[order[s:s + batch_size]]
                loss = nn.functional.mse_loss(d(e(xb)), xb)
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(xb)
            sched.step()
            curve.append(total / len(zt))
    enc = LatentEncoder("ae", mean, std, p, enc=e, dec=d)
    mse, ve = _errors(enc, np.ascontiguousarray(z_va))
    return enc, TrainResult(mse, ve, curve, len(tr), len(va))
