"""Typed training config of the continual trainer, with named budget presets.

``TrainConfig`` holds every number of method.md sections 4-7 (architecture, loss weights, optimiser,
early stopping). A budget is a preset of the epoch/early-stopping fields (and, for
``benchmark``, the recall loss): ``paper`` is the released code's schedule, ``quick`` a small one
for CI and the demo, ``benchmark`` the affordable claim-check schedule. All are plain config: the
code path is the same. Any field can be overridden with ``--set train.dotted.key=value``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, Field

from ctl_data.errors import ConfigError
from ctl_data.overrides import ConfigSection, apply_overrides, validate

#: Bounds of an MLP's hidden layers: far beyond the paper's (<= 48 wide, 4 deep), low enough that
#: a typo cannot allocate gigabytes of weights per member.
MAX_WIDTH, MAX_LAYERS = 4096, 16


def _positive_widths(v: list[int]) -> list[int]:
    if not v or min(v) <= 0 or max(v) > MAX_WIDTH or len(v) > MAX_LAYERS:
        raise ValueError(f"hidden widths must be a non-empty list of at most {MAX_LAYERS} "
                         f"positive ints <= {MAX_WIDTH}, got {v}")
    return v


#: Hidden layer widths of an MLP: a non-empty list of positive ints.
HiddenWidths = Annotated[list[int], AfterValidator(_positive_widths)]


def _unique(v: list[str]) -> list[str]:
    if len(set(v)) != len(v):
        raise ValueError(f"columns must not repeat, got {v}")
    return v


#: Velocity input columns (``contacts.state_inputs`` names), each at most once.
VColumns = Annotated[list[Literal["vx", "wz", "v_cmd", "w_cmd"]], AfterValidator(_unique)]


class EnsembleConfig(ConfigSection):
    """Probabilistic ensemble T (method.md section 4)."""

    members: int = Field(5, ge=1, le=64, description="Ensemble size M (<= 64: cost grows "
                         "linearly; the paper uses 5).")
    hidden: HiddenWidths = Field([16, 32, 32, 16], description="Hidden layer widths.")
    negative_slope: float = Field(0.01, ge=0, le=1, description="LeakyReLU slope (<= 1).")
    min_variance: float = Field(1e-5, gt=0, le=1, description="Added to softplus of the variance "
                                "head (z-scored units: <= 1).")
    weight_decay: float = Field(0.0, ge=0, le=10, description="Decoupled weight decay of T's "
                                "optimiser (AdamW; 0 = plain Adam, the paper's).")
    bootstrap: bool = Field(False, description="Each member trains on its own bootstrap "
                            "resample of d^i's training rows (drawn once per stage from the "
                            "seed's training stream); false = every member sees every row.")
    input_noise: float = Field(0.0, ge=0, le=10, description="Std of Gaussian noise added to "
                               "the z-scored phi inputs of T's training batches (0 = none).")


class RecallConfig(ConfigSection):
    """Conditional VAE recall model R (method.md section 5)."""

    hidden: HiddenWidths = Field([24, 48, 48, 24],
                                 description="Hidden widths of encoder and decoder.")
    latent: int = Field(6, ge=1, le=256, description="Latent dimension of z (<= 256).")
    negative_slope: float = Field(0.01, ge=0, le=1, description="LeakyReLU slope (<= 1).")
    loss: Literal["infovae", "released", "elbo"] = Field(
        "elbo", description="Default elbo: the best held-out reconstruction measured on the "
        "demo's d1 (docs/train.md, Budgets). infovae = squared error summed over phi + KL + MMD "
        "of kernel "
        "sums weighted mmd_weight / (B (B-1)) (this project's variant); released = the released "
        "code's loss exactly (MSE mean over features and samples + KL + 99 / (B (B-1)) x MMD of "
        "kernel means, kernel exp(-mean((a-b)^2) / (2 latent))); elbo = squared error summed "
        "over phi + kl_weight x KL.",
    )
    kl_weight: float = Field(1.0, ge=0, le=1e6, description="Weight of KL(q(z|phi,v) || N(0, I)) "
                             "(finite, <= 1e6).")
    mmd_weight: float = Field(
        100.0, ge=0, le=1e9, description="MMD numerator: the MMD sum is weighted mmd_weight / "
        "(B (B-1)) (finite, <= 1e9).",
    )
    velocity_sampling: Literal["limits", "batch", "seen"] = Field(
        "limits", description="limits = v^r uniform in the robot limits (paper), a measured "
        "column beside its command column (vx with v_cmd, wz with w_cmd) as the command times a "
        "traction ratio uniform in d1's 1-99% range of measured / command, clipped to the "
        "limits; batch = the current batch's v repeated num_recall times (released code); "
        "seen = a cell of the histogram of the velocities driven in the past environments "
        "(16 bins per column over the limits, an equal share per environment), uniform "
        "within it (this project's proposed-seen).",
    )
    num_recall: int = Field(3, ge=1, le=64, description="Recalled samples per real sample in a "
                            "batch (<= 64: a recall batch is num_recall x batch_size rows).")
    samples_saved: int = Field(256, ge=0, le=1_000_000,
                               description="Recalled phi kept per stage for the PCA (<= 1e6).")


class BudgetConfig(ConfigSection):
    """Epochs and early stopping of one model's training."""

    max_epochs: int = Field(2000, ge=1, le=1_000_000, description="Upper bound on epochs (<= 1e6).")
    check_every: int = Field(20, ge=1, le=1_000_000, description="Validate every this many epochs.")
    patience: int = Field(300, ge=1, le=1_000_000, description="Stop after this many checks "
                          "without a better validation loss.")
    restore_best: bool = Field(False, description="After training, restore the weights of the "
                               "best validation check (false: keep the last weights, as the "
                               "released code).")


class MethodConfig(ConfigSection):
    """Weights and thresholds of the continual update (method.md section 6)."""

    lam: float = Field(0.3, ge=0, le=1e6, description="lambda: weight of adaptation/replay/"
                       "distillation (finite, <= 1e6).")
    tau: float = Field(1.5, gt=0, le=1e6, description="Recall filter: keep max_out(s2_ale + "
                       "s2_epi) < tau (normalised units); proposed only, ngr has no filter.")
    epi_ratio: float = Field(1.0, gt=0, le=1e6, description="proposed-epi: a recall weighs "
                             "1 / (1 + r / epi_ratio), r = max over outputs of s2_epi / s2_ale "
                             "under T^{i-1}, in T^i's adaptation term and in R^i's training "
                             "(1: weight 1/2 where the members disagree as much as the noise "
                             "they predict).")
    imost_threshold: float = Field(5.0, gt=0, le=1e9, description="IMOST: a batch becomes a "
                                   "new cluster when its symmetrised KL to every stored cluster "
                                   "exceeds this.")
    cm_update: Literal["union", "per_env_lambda"] = Field(
        "union", description="cm: union = retrain T^i (from T^{i-1}) on d^1..d^i with plain NLL, "
        "every sample weight 1 (paper); per_env_lambda = NLL(d^i) + lambda x NLL(one batch of "
        "each past d^k), summed over k (released code).",
    )


class TrainConfig(ConfigSection):
    """Everything the continual trainer needs besides the data and the method."""

    budget: str = Field("paper", description="Name of the preset the budgets came from.")
    v_columns: VColumns = Field(
        ["vx", "wz"], min_length=1, description="Velocity inputs v, picked from the dataset's "
        "columns: the paper's [vx, wz] (default) or the released code's [vx, wz, v_cmd, w_cmd].",
    )
    label_timing: Literal["same", "next"] = Field(
        "same", description="same = v_k paired with xi_k (paper); next = with the next state's "
        "xi_(k+1) of the same bag and segment (released code).",
    )
    lr: float = Field(1e-3, gt=0, le=10, description="Adam learning rate (T and R; <= 10).")
    batch_size: int = Field(128, ge=2, le=1_000_000, description="Real samples per step (<= 1e6).")
    threads: int = Field(1, ge=1, le=1024, description="torch threads per worker process.")
    ensemble: EnsembleConfig = Field(default_factory=EnsembleConfig)
    recall: RecallConfig = Field(default_factory=RecallConfig)
    method: MethodConfig = Field(default_factory=MethodConfig)
    t_budget: BudgetConfig = Field(default_factory=BudgetConfig, description="Budget of T.")
    r_budget: BudgetConfig = Field(
        default_factory=lambda: BudgetConfig(max_epochs=2000, check_every=1, patience=50),
        description="Budget of R (patience in checks; check_every 1 = epochs).",
    )

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "description": "Released code: up to 2000 epochs, validation ensemble NLL every 20 "
        "epochs with patience 300 checks (T: never stops early) and every epoch with patience 50 "
        "(R); the last weights are kept (no restore of the best check).",
        "t_budget": {"max_epochs": 2000, "check_every": 20, "patience": 300,
                     "restore_best": False},
        "r_budget": {"max_epochs": 2000, "check_every": 1, "patience": 50,
                     "restore_best": False},
    },
    "quick": {
        "description": "CI and demo: up to 30 epochs for T (check every 5, patience 3 checks) "
        "and 60 for R (check every 5, best kept; no early stop, since R's loss sits on a "
        "plateau for its first 20-30 epochs and a short patience stops it there); both restore "
        "the best validated weights.",
        "t_budget": {"max_epochs": 30, "check_every": 5, "patience": 3, "restore_best": True},
        "r_budget": {"max_epochs": 60, "check_every": 5, "patience": 12, "restore_best": True},
    },
    "benchmark": {
        "description": "Claim check on 2 cores: T up to 300 epochs, validated every 5 with "
        "patience 6 checks and the best check restored (early stopping on the validation "
        "split: on held-out drives, dataset.split=bag, T^1's test coverage 0.91 and test NLL "
        "0.05 above val; 300 epochs with the last weights kept memorise the training drives, "
        "coverage 0.74: docs/train.md, 'Generalising to drives not trained on'); R 200 epochs "
        "without early stop, last weights kept, trained with the plain ELBO.",
        "t_budget": {"max_epochs": 300, "check_every": 5, "patience": 6,
                     "restore_best": True},
        "r_budget": {"max_epochs": 200, "check_every": 10, "patience": 1000,
                     "restore_best": False},
        "recall": {"loss": "elbo"},
    },
}

#: What ``--set`` keys of the train config start with.
TRAIN_PREFIX = "train."

def build_train_config(
    budget: str = "paper", overrides: Sequence[str] | dict[str, Any] = ()
) -> TrainConfig:
    """The named preset with ``train.key=value`` overrides applied, validated."""
    if budget not in PRESETS:
        raise ConfigError(f"unknown budget {budget!r} (known: {', '.join(PRESETS)})")
    data = TrainConfig().to_dict()
    data["budget"] = budget
    for k, v in PRESETS[budget].items():
        if k != "description":
            data[k] = {**data[k], **v} if isinstance(v, dict) else v
    apply_overrides(data, overrides, TrainConfig, prefix=TRAIN_PREFIX)
    return train_config_from_dict(data, source="--set")


def train_config_from_dict(data: dict[str, Any], source: str = "train config") -> TrainConfig:
    """Validate a stored or assembled train config; errors name the dotted key."""
    return validate(TrainConfig, data, source, prefix=TRAIN_PREFIX)


def architecture_of(cfg: TrainConfig) -> dict[str, Any]:
    """The part of a config a checkpoint's weights depend on."""
    d = cfg.to_dict()
    return {"ensemble": d["ensemble"],
            "recall": {k: d["recall"][k] for k in ("hidden", "latent", "negative_slope")}}
