"""Latent encoder: AE / PCA fitting, safetensors round trip, `ctl-train encoder` on a tiny bag."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from typer.testing import CliRunner

from ctl_data import cli
from ctl_data.errors import CheckpointError, ConfigError
from ctl_data.visual import backbone as bb
from ctl_data.visual.encoder import LatentEncoder, fit_encoder
from ctl_data.visual.training import TokenReservoir

TINY_REG = bb.VitArch(hidden=24, layers=2, heads=2, registers=4, pos_grid=4)
TOPIC = "/camera/color/image_raw/compressed"


def _tokens(n: int = 2000, d: int = 24, seed: int = 0) -> np.ndarray:
    """Tokens on a 3-d manifold plus noise: an AE with p = 3 can explain most variance."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, 3))
    mix = rng.normal(size=(3, d))
    return (np.tanh(z) @ mix + 0.05 * rng.normal(size=(n, d)) + 4.0).astype(np.float32)


def test_autoencoder_reduces_mse_and_round_trips(tmp_path: Path) -> None:
    toks = _tokens()
    enc, res = fit_encoder(toks, 3, "ae", seed=1, epochs=15, batch_size=128, lr=3e-3)
    assert res.loss_curve[-1] < 0.5 * res.loss_curve[0]
    assert res.variance_explained > 0.8
    assert res.mse < 0.2
    assert res.n_train + res.n_val == len(toks)
    lat = enc.encode(toks[:10])
    assert lat.shape == (10, 3)
    assert lat.dtype == np.float32
    enc.save(tmp_path / "e", {"note": "x"})
    files = sorted(p.name for p in (tmp_path / "e").iterdir())
    assert files == ["encoder.json", "encoder.safetensors"]
    again = LatentEncoder.load(tmp_path / "e")
    np.testing.assert_array_equal(again.encode(toks[:10]), lat)
    assert again.metadata["method"] == "ae"
    assert again.metadata["hidden"] == [60, 40]
    assert len(again.metadata["normalisation"]["mean"]) == 24
    # deterministic given the seed
    enc2, res2 = fit_encoder(toks, 3, "ae", seed=1, epochs=15, batch_size=128, lr=3e-3)
    assert res2.loss_curve == res.loss_curve
    np.testing.assert_array_equal(enc2.encode(toks[:10]), lat)


def test_grid_shaped_tokens_encode() -> None:
    enc, _ = fit_encoder(_tokens(200), 3, "pca")
    grid = _tokens(2 * 4 * 6).reshape(2, 4, 6, 24)
    assert enc.encode(grid).shape == (2, 4, 6, 3)


def test_pca_option(tmp_path: Path) -> None:
    toks = _tokens()
    enc, res = fit_encoder(toks, 3, "pca")
    assert res.loss_curve == []
    assert res.variance_explained > 0.8
    comps = enc.components
    assert comps is not None
    np.testing.assert_allclose(comps @ comps.T, np.eye(3), atol=1e-5)
    enc.save(tmp_path / "p", {})
    np.testing.assert_allclose(LatentEncoder.load(tmp_path / "p").encode(toks[:5]),
                               enc.encode(toks[:5]), atol=1e-6)


def test_encoder_folder_errors(tmp_path: Path) -> None:
    enc, _ = fit_encoder(_tokens(200), 3, "pca")
    enc.save(tmp_path / "e", {})
    with pytest.raises(ConfigError, match=r"exists; pass --overwrite"):
        enc.save(tmp_path / "e", {})
    enc.save(tmp_path / "e", {}, overwrite=True)
    w = tmp_path / "e" / "encoder.safetensors"
    w.write_bytes(w.read_bytes()[:-4] + b"\0\0\0\0")
    with pytest.raises(CheckpointError, match=r"sha256 .* does not match encoder\.json"):
        LatentEncoder.load(tmp_path / "e")
    (tmp_path / "half").mkdir()
    with pytest.raises(CheckpointError, match=r"needs encoder\.json and encoder\.safetensors"):
        LatentEncoder.load(tmp_path / "half")
    with pytest.raises(ConfigError, match=r"at least 4 tokens"):
        fit_encoder(np.zeros((2, 24), np.float32), 3)


def test_reservoir_is_bounded_and_uniform() -> None:
    res = TokenReservoir(100, 1, np.random.default_rng(0))
    for s in range(0, 10_000, 64):
        res.add(np.arange(s, min(s + 64, 10_000), dtype=np.float32)[:, None])
    assert res.seen == 10_000
    assert res.tokens.shape == (100, 1)
    assert 3000 < res.tokens.mean() < 7000  # not just the first tokens


def _write_image_bag(path: Path, n: int = 12, corrupt: tuple[int, ...] = ()) -> Path:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    Img = ts.types["sensor_msgs/msg/CompressedImage"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    rng = np.random.default_rng(0)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(TOPIC, Img.__msgtype__, typestore=ts)
        for i in range(n):
            img = np.zeros((36, 64, 3), np.uint8)
            img[:18] = (40, 120, 40)  # two "terrains": grass-like top, gravel-like bottom
            img[18:] = rng.integers(90, 160, (18, 64, 3), dtype=np.uint8)
            _ok, buf = cv2.imencode(".jpg", img)
            data = np.frombuffer(buf.tobytes() if i not in corrupt else b"notajpeg", np.uint8)
            ns = 1_000_000_000 + i * 100_000_000
            msg = Img(header=Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9),
                                    frame_id="camera"), format="jpeg", data=data)
            w.write(conn, ns, ts.serialize_cdr(msg, Img.__msgtype__))
    return path


SETS = ["visual.image_size=[56,84]", "visual.encoder_training.every_k=2",
        "visual.encoder_training.epochs=3", "visual.encoder_training.batch_size=64"]


def _set_args() -> list[str]:
    return [a for s in SETS for a in ("--set", s)]


def test_cli_train_encoder_on_tiny_bag(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(bb.ARCHITECTURES, "random-vit", TINY_REG)
    bag = _write_image_bag(tmp_path / "tiny", corrupt=(2,))
    out = tmp_path / "encoders" / "tiny"
    runner = CliRunner()
    r = runner.invoke(cli.train_app, ["encoder", "--pipeline", "sim", "--out", str(out),
                                      *_set_args(), str(bag)])
    assert r.exit_code == 0, r.output
    assert "Reconstruction error (held out): normalised MSE" in r.output
    assert "random-vit (random init)" in r.output
    meta = json.loads((out / "encoder.json").read_text())
    assert meta["backbone"]["backbone"] == "random-vit"
    assert meta["backbone"]["random_init"]
    # the default precision is auto: bf16 on a CPU with native bfloat16, fp32 elsewhere
    assert meta["backbone"]["precision"] == bb.resolve_precision("auto")[0]
    assert meta["bags"][0]["images_used"] == 5
    assert meta["bags"][0]["images_failed"] == 1
    assert meta["n_tokens"] == 5 * 24
    assert len(meta["loss_curve"]) == 3
    assert set(meta["reconstruction"]) >= {"mse", "variance_explained"}
    # refuses to overwrite, then replaces with --overwrite (pca), deterministically
    r = runner.invoke(cli.train_app, ["encoder", "--out", str(out), *_set_args(), str(bag)])
    assert r.exit_code == 1
    assert "exists; pass --overwrite" in r.output
    args = ["encoder", "--out", str(out), "--method", "pca", "--overwrite", *_set_args(),
            str(bag)]
    assert runner.invoke(cli.train_app, args).exit_code == 0
    sha = json.loads((out / "encoder.json").read_text())["weights_sha256"]
    assert runner.invoke(cli.train_app, args).exit_code == 0
    assert json.loads((out / "encoder.json").read_text())["weights_sha256"] == sha
    # the extract stage loads it by path
    from ctl_data.pipeline_file import load_pipeline
    from ctl_data.visual import FeatureExtractor

    cfg = load_pipeline("sim", [*SETS, f"visual.encoder={out}"])
    fx = FeatureExtractor.from_config(cfg.visual)
    assert fx.metadata["encoder_sha256"] == sha
    assert fx.metadata["encoder_method"] == "pca"


def test_cli_train_encoder_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(bb.ARCHITECTURES, "random-vit", TINY_REG)
    runner = CliRunner()
    bag = _write_image_bag(tmp_path / "bad", n=3, corrupt=(0, 1, 2))
    r = runner.invoke(cli.train_app, ["encoder", "--out", str(tmp_path / "e"), *_set_args(),
                                      str(bag)])
    assert r.exit_code == 1
    assert "none of the 2 sampled images decodes" in r.output
    r = runner.invoke(cli.train_app, ["encoder", "--out", str(tmp_path / "e"), "--set",
                                      "topics.image=/nope", str(bag)])
    assert r.exit_code == 1
    assert "topics.image '/nope' is not in the bag" in r.output
    r = runner.invoke(cli.train_app, ["encoder", "--out", str(tmp_path / "e"), "--set",
                                      "visual.backbone=dinov2_vits14_reg", str(bag)])
    assert r.exit_code == 1
    assert "visual.weights is not set" in r.output
    r = runner.invoke(cli.train_app, ["encoder", "--out", str(tmp_path / "e"), "--method",
                                      "svd", str(bag)])
    assert r.exit_code == 1
    assert "--method 'svd': expected ae or pca" in r.output
