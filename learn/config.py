"""Frozen, validated configuration of the learned model, its training and its evaluation.

Sections ``[model]``, ``[train]`` and ``[eval]`` of the same TOML file that holds the
flow (``taichi_cfd.config``); the input resolution and channels come from its
``[observation]`` section, so a model and the data it reads are described in one place.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any

from taichi_cfd.config import ConfigError, build_section

MODEL_KINDS = ("koopman", "takeishi", "vbf", "dmd", "hdmd")
SPLITS = ("time", "episode")


@dataclass(frozen=True)
class ModelConfig:
    """The autoencoder (Morton et al. 2018)."""

    kind: str = "koopman"
    """Which dynamics model: 'koopman' (Morton et al. 2018), 'takeishi' (Takeishi et al. 2017),
    'vbf' (Deep Variational Bayes Filter, Karl et al. 2017), 'dmd' (DMDc on POD coefficients) or 'hdmd'
    (DMDc on time-delay coordinates of the POD coefficients, ``learn.hankel``)."""
    widths: tuple[int, ...] = (16, 32, 64, 64)
    """Filters per stride-2 level; the paper: 256, 128, 64, 32, 16 on 128 x 256 inputs."""
    latent: int = 32
    """Size of the latent state c (for 'dmd': the number of POD modes r; for 'vbf': z and the features)."""
    forced: bool = True
    """Learn a global input matrix B (c_{t+1} = A c_t + B u_t); False: unforced, no B."""
    pod: bool = False
    """Koopman, Takeishi and the VBF: a linear POD path beside the encoder and decoder, c = Phi x + E(x),
    x^ = Phi^T c + G(c), starting from the POD projection (``learn.model``)."""
    global_a: bool = False
    """Koopman: one learned A for all windows (a parameter like B; with ``pod`` it starts at the DMD
    fit of the POD coefficients) instead of the paper's A refitted on each window's first steps;
    the history then gives only the initial state."""
    max_radius: float = 1.0
    """At prediction (not in training), eigenvalues of the fitted A beyond this modulus are
    scaled back onto it, so no latent mode grows; 0 uses A as fitted (the paper)."""
    noise: int = 32
    """VBF: size of the process noise w."""
    mixtures: int = 4
    """VBF: K, the base matrices A_k, B_k, C_k mixed at every step (Karl et al.: 4)."""
    hidden: int = 128
    """VBF: width of the LSTM and of the one-hidden-layer networks."""
    delays: int = 4
    """hdmd: d, the earlier coefficient vectors and inputs in the state (s_t = a_t .. a_{t-d}, u_{t-1} .. u_{t-d})."""
    rollout: int = 0
    """hdmd: after the one-step ridge fit, refine M and b on the error of rollouts this many steps long
    from every training frame (``learn.hankel.refine``); 0: the one-step fit alone."""
    rollout_iters: int = 50
    """hdmd with ``rollout``: L-BFGS iterations of the refinement (the iterate with the lowest rollout
    error on the validation frames is kept)."""
    landau: int = 0
    """hdmd: q > 0 adds the mean-field terms of the first q POD coefficients to the delay model,
    W [rho^2, rho^2 a_1..a_q, u a_1..a_q] with rho^2 = a_1^2 + a_2^2 (the shedding pair's amplitude:
    Landau saturation and the mean-flow shift, and the input acting on the leading modes;
    ``learn.hankel.landau_features``); 0: the linear delay model."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        if self.kind not in MODEL_KINDS:
            raise ConfigError(f"model.kind = {self.kind!r} is not one of {', '.join(MODEL_KINDS)}")
        if not self.widths or min(self.widths) < 1:
            raise ConfigError(f"model.widths = {self.widths}: give at least one positive width")
        if self.latent < 1:
            raise ConfigError(f"model.latent = {self.latent} must be >= 1")
        if min(self.noise, self.mixtures, self.hidden) < 1:
            raise ConfigError("model.noise, model.mixtures and model.hidden must be >= 1")
        if self.max_radius < 0:
            raise ConfigError(f"model.max_radius = {self.max_radius} must be >= 0 (0: no clipping)")
        if not isinstance(self.delays, int) or not 0 <= self.delays <= 16:
            raise ConfigError(f"model.delays = {self.delays!r} must be an integer in [0, 16] (the history holds 16 "
                              "transitions)")
        if not isinstance(self.landau, int) or not (self.landau == 0 or 2 <= self.landau <= self.latent):
            raise ConfigError(f"model.landau = {self.landau!r} must be 0 (off) or an integer q in [2, model.latent = "
                              f"{self.latent}]: the terms use the first two POD coefficients' amplitude")
        if self.rollout < 0:  # each field's own range first, then how fields combine
            raise ConfigError(f"model.rollout = {self.rollout} must be >= 0 (0: the one-step fit; n > 0: refine on "
                              "n-step rollouts)")
        if self.rollout_iters < 1:
            raise ConfigError(f"model.rollout_iters = {self.rollout_iters} must be >= 1")
        if self.landau and self.rollout:
            raise ConfigError("model.landau and model.rollout cannot be combined (the rollout refinement is for the "
                              "linear delay model): set one of them to 0")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation (Adam, clipping, halving on plateau; Morton et al. 2018)."""

    window: int = 33
    """Frames per window, T + 1 (the paper: 33)."""
    stride: int = 1
    """Offset between staggered windows, snapshots."""
    batch: int = 8
    """Windows per batch."""
    group: int = 4
    """Consecutive windows drawn together; the frames they share are encoded once."""
    epochs: int = 50
    lr: float = 7.5e-4
    weight_decay: float = 1e-4
    """L2 weight regularisation (Adam weight decay). Our loss is a mean over pixels (the paper's
    code sums), so this weighs ~1e4 times more against the data; a sweep of 0 / 1e-6 / 1e-4 on the
    quick demo's campaign moved the held-out errors by 2 - 4 points in no order and shrank B by
    10 % (docs/learning.md), so the paper's value stays."""
    clip: float = 5.0
    """Global gradient-norm clip."""
    patience: int = 2
    """Epochs without validation improvement before the learning rate is halved."""
    max_decays: int = 3
    """Early stop after this many halvings (the paper: 3)."""
    max_updates: int = 0
    """A budget in optimizer updates (batches) beside ``epochs``, whichever comes first (0: epochs
    only); e.g. a baseline given a fixed amount of work on a large data set."""
    max_minutes: float = 0.0
    """A safety cap, not the budget (``epochs`` is): stop after this wall time (0: no cap), keep the
    best weights so far and say so (``budget_cut`` in model.json and the demo's summary)."""
    fit_fraction: float = 0.5
    """A is fitted on this fraction of the T transitions (the paper: half)."""
    ridge: float = 1.0
    """Ridge lambda of the least-squares fit of A."""
    latent_weight: float = 0.0
    """Weight of an optional latent-prediction term ||c^ - g(x)||^2 (0: the paper's loss)."""
    split: str = "time"
    """Split by contiguous 'time' blocks of each episode or by whole 'episode's."""
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    """Train, validation and test fractions."""
    normalise: str = "field"
    """'field': subtract the training frames' time-mean field point by point and divide by the
    per-channel std of the fluctuations; 'channel': per-channel mean and std (the paper)."""
    centre: str = ""
    """With ``normalise = "field"``: an episode file whose last snapshot is the centre of the normalisation in
    place of the training frames' time-mean field - the Re's base flow (``koop sim --base-flow``), so that the
    model's coordinates are deviations from that equilibrium and c = 0, a fixed point of a linear model under
    u = 0, is the base flow itself ("": the time-mean field)."""
    relative: float = 0.0
    """DMD on time delays (``hdmd``): weigh each transition of the least-squares fit by 1 / (|a_t|^2 + f^2 m), a_t its
    newest POD coefficients (the deviation from the normalisation's centre), m the mean |a_t|^2 of the data and f
    this value: the fit then minimises the relative one-step error, so that a regime counts by its number of
    transitions and not by its amplitude - the many small deviations near the centre (the base flow, with
    ``centre``) as much as the limit cycle's large ones, whose squared errors dominate a plain fit (a_t must not pass
    near 0 within a regime: a limit cycle's shedding pair never does); the weights scaled to mean 1, so that
    ``ridge`` keeps its scale (0: the plain fit)."""
    mirror: bool = False
    """Add each episode's mirror image about y = 0 to the data (frames reflected, inputs and lift negated;
    ``learn.symmetry``): the flow's reflection symmetry as data, twice the frames; needs an observation grid
    symmetric in y."""
    kl_anneal: float = 4.0
    """VBF: epochs over which the KL weight rises linearly from 0.01 to 1."""
    bf16: bool = True
    """bfloat16 autocast for the convolutions on the CPU (AMX); the least squares stay fp32."""
    seed: int = 0
    """Seeds the initialisation, the data order and the VBF's sampling."""
    threads: int = 2
    """Torch's CPU threads for training, evaluation and the models inside MPC: a number in the
    config, not the machine's core count, so that a run's numbers do not move with the machine."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "fractions", tuple(float(f) for f in self.fractions))
        if self.max_updates < 0:
            raise ConfigError(f"train.max_updates = {self.max_updates} must be >= 0 (0: no limit)")
        if not self.max_minutes >= 0:
            raise ConfigError(f"train.max_minutes = {self.max_minutes} must be >= 0 (0: no safety cap)")
        if self.threads < 1:
            raise ConfigError(f"train.threads = {self.threads} must be >= 1")
        if self.window < 3:
            raise ConfigError(f"train.window = {self.window} must be >= 3")
        if not 0 < self.fit_fraction <= 1:
            raise ConfigError(f"train.fit_fraction = {self.fit_fraction} must lie in (0, 1]")
        if self.stride < 1 or self.batch < 1 or self.group < 1 or self.epochs < 1:
            raise ConfigError("train.stride, train.batch, train.group and train.epochs must be >= 1")
        if self.normalise not in ("channel", "field"):
            raise ConfigError(f"train.normalise = {self.normalise!r} is not one of channel, field")
        if self.centre and self.normalise != "field":
            raise ConfigError(f"train.centre = {self.centre!r} replaces the time-mean field: it needs "
                              "train.normalise = \"field\"")
        if self.split not in SPLITS:
            raise ConfigError(f"train.split = {self.split!r} is not one of {', '.join(SPLITS)}")
        if len(self.fractions) != 3 or min(self.fractions) < 0 or abs(sum(self.fractions) - 1) > 1e-6:
            raise ConfigError(f"train.fractions = {self.fractions}: three non-negative numbers summing to 1")
        if self.kl_anneal < 0:
            raise ConfigError(f"train.kl_anneal = {self.kl_anneal} must be >= 0")
        if not (math.isfinite(self.relative) and 0 <= self.relative <= 1e3):
            raise ConfigError(f"train.relative = {self.relative} must lie in [0, 1000] (0: the plain least squares; "
                              "e.g. 0.01: deviations below 1 % of the data's rms weigh as if at 1 %)")
        if self.lr <= 0 or self.ridge < 0 or self.weight_decay < 0 or self.clip <= 0:
            raise ConfigError("train.lr and train.clip must be > 0, train.ridge and train.weight_decay >= 0")

    @property
    def fit_steps(self) -> int:
        """Transitions A is fitted on: fit_fraction of T = window - 1."""
        return max(1, round(self.fit_fraction * (self.window - 1)))


@dataclass(frozen=True)
class EvalConfig:
    """The paper's prediction protocol."""

    sequences: int = 20
    """Test sequences, evenly spaced over the test data."""
    history: int = 16
    """Transitions the dynamics are fitted on before predicting (the paper: 16)."""
    horizons: tuple[int, ...] = (32, 64, 128)
    """Prediction lengths in steps."""
    table_steps: tuple[int, ...] = (16, 32, 64, 128)
    """Steps at which the comparison table reports the mean errors."""
    control_horizon: int = 16
    """The MPC's view: steps predicted from the newest frame after the history (the MPC horizon)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "horizons", tuple(sorted(int(h) for h in self.horizons)))
        object.__setattr__(self, "table_steps", tuple(sorted(int(t) for t in self.table_steps)))
        if not self.table_steps or self.table_steps[0] < 1:
            raise ConfigError(f"eval.table_steps = {self.table_steps}: give steps >= 1")
        if self.sequences < 1 or self.history < 1 or self.control_horizon < 1:
            raise ConfigError("eval.sequences, eval.history and eval.control_horizon must be >= 1")
        if not self.horizons or self.horizons[0] <= self.history:
            raise ConfigError(f"eval.horizons {self.horizons} must all exceed eval.history = {self.history}")


SECTIONS = {"model": ModelConfig, "train": TrainConfig, "eval": EvalConfig}


@dataclass(frozen=True)
class LearnConfig:
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "LearnConfig":
        return cls(**{name: build_section(SECTIONS[name], data.get(name, {}), name) for name in SECTIONS})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)
