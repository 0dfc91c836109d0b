"""The paper's prediction protocol, for any ``DynamicsModel``.

``eval.sequences`` test sequences of L = max(horizons) + 1 snapshots over the test data: the
frame-disjoint tiles of L frames first, then sequences between them (``sequence_starts``).
Each model encodes the first n + 1 frames, fits its dynamics on those n
transitions (n = the model's own ``history`` where it has one - Takeishi and the VBF: 32,
the paper's protocol - else ``eval.history``, 16), rolls out L steps from the first frame
under the recorded inputs and decodes; every model is called through the same interface. Errors per step t (t = 0 is the first frame), in physical units:

    rel_err(t)   = L1(x^_t - x_t) / L1(x_t)                    (the paper's metric)
    fluct_err(t) = L1(x^_t - x_t) / L1(x_t - x_mean)            (x_mean: time-mean test field)
    probe_err(t) = mean_p |v^_p - v_p| / rms_t(v_p - mean v_p)  (y-velocity at the probes)

Beside the models, two reference predictors scored by the same protocol (a metric means
something only next to what a trivial answer scores on it): ``mean_field``, the time-mean field
of the training data (the first model's field normaliser; else the test data's, and it says so),
and ``persistence``, the last history frame held (x^_t = x_min(t, n), n = ``eval.history``).

The MPC's view (``eval.control_horizon`` T = 16, models with linear latent dynamics): A from the
same n-step history, then T steps from the newest encoded frame c_n under the recorded inputs -
what ``koop mpc`` predicts at every interval - scored on probe v and on a lift proxy (a linear
read-out of C_L from the frame, ``LiftReadout``), each as mean |error| / rms of the truth over
the T steps; the references: the mean field and the newest frame held. Every summary is given
for all sequences and per signal kind (``EpisodeArrays.signal``: steps, feedback, mpc, ...).

Mean and std over the sequences. A horizon h summarises steps 1..h: ``_mean`` averages the
across-sequence mean over them, ``_max`` is its largest value; ``ahead_fluct_mean`` the fluctuation error
over the h steps after the last frame whose truth the model's prediction uses (``last_seen``: frame 0 for a
global linear model, d for the delay model, the history's n for a refitted A or a filter), so that models
that see different numbers of frames are compared at the same lead times; the table gives the
across-sequence mean at single steps (``eval.table_steps``). Sequences that share frames are
not independent samples: for each horizon the sequences are grouped into blocks of overlapping
ones (a new block wherever a sequence shares no frame of steps 0..h with the previous block),
``independent`` counts the blocks, and ``_ci90`` is a 90 % bootstrap interval of ``_mean`` that
resamples whole blocks (a cluster bootstrap, 2000 draws, seed 0), so its width reflects the
independent samples, not the overlapping ones. Data a model was trained on
(same content hash) is used only from its test block, so no test sequence overlaps training.
"""

from __future__ import annotations

import csv
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from learn.config import EvalConfig
from learn.data import EpisodeArrays
from learn.dynamics import DynamicsModel, LinearDynamics, ModelError, check_data
from learn.linear import pod
from taichi_cfd.config import ConfigError
from taichi_cfd.datafile import atomic_path
from taichi_cfd.figures import save_figure
from taichi_cfd.observation import velocity
from taichi_cfd.show import field_gif, vorticity_of

# matplotlib is imported in error_figures, the one place that draws: koop.report imports this module without it


def unseen_range(ep: EpisodeArrays, models: list[DynamicsModel]) -> tuple[int, int]:
    """Snapshots [lo, hi) of an episode that no model saw in training."""
    n = len(ep.frames)
    lo = 0
    for m in models:
        info = m.meta.get("data", {})
        if ep.content_hash and ep.content_hash in info.get("hashes", []):
            fr = info.get("fractions", (0.8, 0.1, 0.1))
            if info.get("split", "time") == "episode":
                raise ModelError(f"{ep.path}: this episode was part of the model's training set; "
                                 "evaluate on another episode")
            lo = max(lo, int(round((fr[0] + fr[1]) * n)))
    return lo, n


def sequence_starts(ranges: list[tuple[int, int]], length: int, count: int) -> list[tuple[int, int]]:
    """Up to ``count`` (episode, start) pairs of sequences of ``length`` frames: first the tiles
    (back to back in each episode's range, so frame-disjoint at the longest horizon: every one an
    independent sample), then, while ``count`` allows, sequences offset by a fraction of ``length``
    between them; sorted. Fewer tiles than ``count``: evenly spaced ones of the tiles."""
    tiles = [(e, lo + k * length) for e, (lo, hi) in enumerate(ranges) for k in range(max(0, hi - lo) // length)]
    if not tiles:
        return []
    if count <= len(tiles):
        return [tiles[i] for i in np.unique(np.round(np.linspace(0, len(tiles) - 1, count)).astype(int))]
    per = min(-(-count // len(tiles)), length)  # sequences per tile, offset by length / per
    extra = [(e, s + round(j * length / per)) for j in range(1, per) for e, s in tiles
             if s + round(j * length / per) + length <= ranges[e][1]]
    return sorted(set(tiles + extra[: count - len(tiles)]))


def probe_sampler(ep: EpisodeArrays, h: int, w: int):
    """Bilinear weights from the observation grid to the probe points; None without probes."""
    if ep.probe_xy is None or len(ep.probe_xy) == 0:
        return None
    x0, x1, y0, y1 = ep.extent
    fi = (ep.probe_xy[:, 0] - x0) / (x1 - x0) * (w - 1)
    fj = (ep.probe_xy[:, 1] - y0) / (y1 - y0) * (h - 1)
    i0 = np.clip(np.floor(fi).astype(int), 0, w - 2)
    j0 = np.clip(np.floor(fj).astype(int), 0, h - 2)
    wx, wy = fi - i0, fj - j0

    def sample(f: np.ndarray) -> np.ndarray:  # (..., H, W) -> (..., P)
        return ((1 - wx) * (1 - wy) * f[..., j0, i0] + wx * (1 - wy) * f[..., j0, i0 + 1]
                + (1 - wx) * wy * f[..., j0 + 1, i0] + wx * wy * f[..., j0 + 1, i0 + 1])
    return sample


def y_velocity(x: np.ndarray, channels: list[str]) -> np.ndarray | None:
    """(..., C, H, W) -> (..., H, W) v / U, or None when the channels do not give it."""
    return velocity(x, channels, "y")


def model_history(model: DynamicsModel, default: int) -> int:
    """Transitions the model fits its dynamics on: its own ``history``, else the evaluation's."""
    return getattr(model, "history", None) or default


def last_seen(model: DynamicsModel, history: int) -> int:
    """The last frame of a sequence whose truth the model's prediction uses, given ``history`` transitions:
    the model's ``last_seen(history)`` (a global linear model: its initial state's frame), else ``history``
    (dynamics fitted on it, or a filter run through it)."""
    own = getattr(model, "last_seen", None)
    return int(own(history)) if callable(own) else history


def predict(model: DynamicsModel, frames: torch.Tensor, u: torch.Tensor, history: int, steps: int,
            max_radius: float | None = None) -> torch.Tensor:
    """frames (S, >= history + 1, C, H, W), u (S, >= steps) -> predictions (S, steps, C, H, W), physical;
    A's eigenvalues clipped to ``max_radius`` (None: the model's own ``max_radius``)."""
    c = model.encode(frames[:, : history + 1])
    dyn = model.fit_dynamics(c, u[:, :history], max_radius=max_radius)
    return model.decode(model.rollout(dyn, u, steps))


def control_predict(model: DynamicsModel, frames: torch.Tensor, u: torch.Tensor, history: int,
                    horizon: int, max_radius: float | None = None) -> torch.Tensor | None:
    """The MPC's prediction: A from the history's n transitions, then from the newest encoded frame
    c_n under the recorded inputs u_n..u_{n+T-1}. frames (S, >= n + 1, C, H, W), u (S, >= n + T)
    -> (S, T + 1, C, H, W) physical, steps n..n+T; None for a model without a state to restart from (the VBF)."""
    c = model.encode(frames[:, : history + 1])
    dyn = model.fit_dynamics(c, u[:, :history], max_radius=max_radius)
    if not isinstance(dyn, LinearDynamics) and not hasattr(dyn, "restart"):
        return None
    newest = model.state(c, u[:, :history]) if hasattr(model, "state") else c[:, history]  # a delay state
    # from the newest state: a linear model's A, B, or a nonlinear map restarted there (``learn.hankel``)
    dyn = LinearDynamics(dyn.a, dyn.b, newest) if isinstance(dyn, LinearDynamics) else dyn.restart(newest)
    return model.decode(dyn.rollout(u[:, history:], horizon + 1))


@dataclass(frozen=True)
class LiftReadout:
    """A linear read-out of the lift coefficient from an observed snapshot (the lift proxy):

        C_L(t) ~ w . P z_t + beta_0 u_t + beta_1 u_{t-1} + b,   z_t = (x_t - x_bar) / s   (D,)

    P (k, D): the first k POD modes of the evaluated true frames z (s: per-channel std of the
    fluctuations), w, beta, b by least squares on the recorded C_L. The input terms cancel in a
    prediction error, so the proxy error of a predicted frame is |w . P (x^ - x) / s| / std(C_L).
    """

    mean: np.ndarray   # (C, H, W) x_bar
    scale: np.ndarray  # (C, 1, 1) s
    weights: np.ndarray  # (D,) w . P / s, flattened
    cl_std: float
    r2: float          # fraction of the C_L variance the read-out explains on the frames it was fitted on

    def error(self, pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
        """(..., C, H, W) pairs -> (...) |proxy(x^) - proxy(x)| / std(C_L)."""
        d = (pred - truth).reshape(*pred.shape[:-3], -1)
        return np.abs(d @ self.weights) / self.cl_std


def lift_readout(episodes: list[EpisodeArrays], ranges: list[tuple[int, int]], modes: int = 16,
                 frames: int = 1200) -> LiftReadout | None:
    """The lift read-out fitted on up to ``frames`` evenly spaced unseen frames; None without C_L."""
    idx = [(e, i) for e, (lo, hi) in enumerate(ranges) for i in range(max(lo, 1), hi)
           if episodes[e].cl is not None]
    if len(idx) < 2 * modes:
        return None
    idx = [idx[k] for k in np.unique(np.linspace(0, len(idx) - 1, min(frames, len(idx))).astype(int))]
    x = np.stack([episodes[e].frames[i] for e, i in idx]).astype(np.float64)  # (N, C, H, W)
    mean = x.mean(0)
    scale = np.sqrt(((x - mean) ** 2).mean(axis=(0, 2, 3)))[:, None, None] + 1e-12
    z = ((x - mean) / scale).reshape(len(x), -1)  # (N, D), N <= frames << D
    p = pod(torch.from_numpy(z), modes)[0].numpy()  # (k, D)
    cl = np.array([episodes[e].cl[i] for e, i in idx])
    feats = np.column_stack([z @ p.T, [episodes[e].u[i] for e, i in idx], [episodes[e].u[i - 1] for e, i in idx],
                             np.ones(len(idx))])
    coef = np.linalg.lstsq(feats, cl, rcond=None)[0]
    resid = cl - feats @ coef
    std = float(cl.std()) + 1e-12
    weights = ((coef[:modes] @ p).reshape(mean.shape) / scale).reshape(-1)
    return LiftReadout(mean.astype(np.float32), scale, weights, std, float(1 - resid.var() / std**2))


def reference_predictors(models: dict[str, DynamicsModel], mean_field: np.ndarray, n: int) -> tuple[dict, str]:
    """name -> f(truth (S, L, C, H, W)) -> prediction of the same shape; and where the mean field came from
    (the training data: the first model's field normaliser; else the test data's ``mean_field``)."""
    train_mean = next((m.norm.mean for m in models.values()
                       if getattr(getattr(m, "norm", None), "mean", np.zeros(1)).ndim == 3
                       and not m.meta.get("learn_config", {}).get("train", {}).get("centre")), None)  # not a base flow
    mean = train_mean if train_mean is not None else mean_field
    hold = lambda x: np.concatenate([x[:, : n + 1], np.repeat(x[:, n: n + 1], x.shape[1] - n - 1, axis=1)], axis=1)
    return {"mean_field": lambda x: np.broadcast_to(mean, x.shape),
            "persistence": hold}, ("training data" if train_mean is not None else "test data (no field normaliser)")


@dataclass(frozen=True)
class Protocol:
    """What ``evaluate`` scores: the test sequences and their lengths, fixed before any prediction."""

    ranges: list[tuple[int, int]]  # per episode: the unseen snapshots [lo, hi)
    horizons: list[int]  # the eval.horizons the data are long enough for
    length: int  # frames per sequence: the longest horizon + 1
    history: dict[str, int]  # per model: the steps it fits its dynamics on
    starts: list[tuple[int, int]]  # (episode, first frame) of each sequence
    n_c: int  # the MPC's view: n_c fitted steps, then t_c predicted from the newest frame
    t_c: int
    control: bool  # the sequences are long enough for the MPC's view


def protocol(models: dict[str, DynamicsModel], episodes: list[EpisodeArrays], cfg: EvalConfig) -> Protocol:
    """Check the models against the data (channels, grid) and lay out the sequences; refuse data
    too short for the shortest horizon, or a horizon a model's history covers."""
    if not models:
        raise ValueError("no models to evaluate")
    ms = list(models.values())
    for ep in episodes:
        for m in ms:
            check_data(m, ep.channels, ep.frames.shape[2:], str(ep.path))
    ranges = [unseen_range(ep, ms) for ep in episodes]
    avail = max(hi - lo for lo, hi in ranges)
    horizons = [h for h in cfg.horizons if h + 1 <= avail]
    if not horizons:
        raise ModelError(f"the test data hold at most {avail} unseen snapshots per episode; the shortest "
                         f"horizon {cfg.horizons[0]} needs {cfg.horizons[0] + 1}: simulate a longer test episode")
    length = horizons[-1] + 1
    hist = {name: model_history(m, cfg.history) for name, m in models.items()}
    if max(hist.values()) >= length:
        raise ModelError(f"a model fits its dynamics on {max(hist.values())} steps; the longest horizon "
                         f"{horizons[-1]} must exceed it (eval.horizons)")
    n_c, t_c = cfg.history, cfg.control_horizon
    return Protocol(ranges, horizons, length, hist, sequence_starts(ranges, length, cfg.sequences), n_c, t_c,
                    n_c + t_c + 1 <= length)


@dataclass(frozen=True)
class TruthStatistics:
    """The truth side of the normalised errors, from each episode's unseen snapshots."""

    mean_field: dict[int, np.ndarray]  # episode -> the time-mean field (C, H, W)
    samplers: dict  # episode -> v field -> probe values (or None: no probes)
    probe_scale: dict[int, np.ndarray]  # episode -> rms of v' at each probe (P,)


def truth_statistics(episodes: list[EpisodeArrays], ranges: list[tuple[int, int]]) -> TruthStatistics:
    ch = episodes[0].channels
    mean_field = {e: ep.frames[lo:hi].mean(0) for e, (ep, (lo, hi)) in enumerate(zip(episodes, ranges))}
    samplers = {e: probe_sampler(ep, *ep.frames.shape[2:]) for e, ep in enumerate(episodes)}
    probe_scale = {}
    for e, ep in enumerate(episodes):
        v = y_velocity(ep.frames[ranges[e][0]: ranges[e][1]], ch)
        if samplers[e] is not None and v is not None:
            pv = samplers[e](v)  # (N, P)
            probe_scale[e] = np.sqrt(((pv - pv.mean(0)) ** 2).mean(0)) + 1e-12
    return TruthStatistics(mean_field, samplers, probe_scale)


def predictors(models: dict[str, DynamicsModel], refs: dict, oracles: dict | None, proto: Protocol,
               max_radius: float | None = None) -> tuple[dict, dict]:
    """name -> f(truth (S, L, C, H, W), u (S, L)) -> prediction (S, L, C, H, W): the models, the
    reference predictors and the oracles; and the MPC's view (steps n..n+T from the newest frame,
    (S, T + 1, C, H, W)): the linear latent models and the references. ``max_radius``: every
    model's eigenvalue clip (None: each model's own)."""
    taken = (set(refs) | set(oracles or {})) & set(models)
    if taken or set(refs) & set(oracles or {}):
        raise ModelError(f"model names {sorted(taken)} are taken by the reference predictors or oracles")
    full = {name: (lambda x, uu, m=m, n=proto.history[name]:
                   predict(m, torch.from_numpy(x), uu, n, proto.length, max_radius).cpu().numpy())
            for name, m in models.items()}
    full.update({name: (lambda x, uu, f=f: f(x)) for name, f in refs.items()})
    full.update({name: (lambda x, uu, f=f: f(x, uu.numpy())) for name, f in (oracles or {}).items()})
    view = {}
    if proto.control:
        n_c, t_c = proto.n_c, proto.t_c
        for name, m in models.items():
            view[name] = (lambda x, uu, m=m: _numpy(control_predict(m, torch.from_numpy(x), uu, n_c, t_c, max_radius)))
        if refs:  # the mean field, and the newest frame held
            view["mean_field"] = lambda x, uu: refs["mean_field"](x[:, n_c: n_c + t_c + 1])
            view["persistence"] = lambda x, uu: np.repeat(x[:, n_c: n_c + 1], t_c + 1, axis=1)
    return full, view


def score(episodes: list[EpisodeArrays], proto: Protocol, truth_stats: TruthStatistics, full: dict, view: dict,
          readout: "LiftReadout | None", sample_from: set[str], chunk: int = 4) -> tuple[dict, dict, dict | None]:
    """Every predictor on every sequence, ``chunk`` sequences at a time: per-step errors
    {name: {rel, fluct, probe: (S, L)}}, the MPC's view {name: {probe, lift: (S, T)}}, and the
    first sequence with the predictions of ``sample_from`` (for the animation)."""
    ch = episodes[0].channels
    n_c, t_c, length, starts = proto.n_c, proto.t_c, proto.length, proto.starts
    errs = {name: {k: np.zeros((len(starts), length)) for k in ("rel", "fluct", "probe")} for name in full}
    control_errors = {name: {k: np.full((len(starts), t_c), np.nan) for k in ("probe", "lift")} for name in view}
    sample = None
    for s0 in range(0, len(starts), chunk):
        part = starts[s0: s0 + chunk]
        rows = slice(s0, s0 + len(part))
        truth = np.stack([episodes[e].frames[s: s + length] for e, s in part])  # (S, L, C, H, W)
        u = torch.from_numpy(np.stack([episodes[e].u[s: s + length] for e, s in part]))
        # the truth side of every error, once per chunk: L1(x), L1(x - x_mean), probe v
        l1 = np.abs(truth).sum(axis=(2, 3, 4))  # (S, L)
        l1_fluct = np.stack([np.abs(truth[j] - truth_stats.mean_field[e]).sum(axis=(1, 2, 3))
                             for j, (e, _) in enumerate(part)])  # (S, L)
        v_truth = [truth_stats.samplers[e](y_velocity(truth[j], ch)) if e in truth_stats.probe_scale else None
                   for j, (e, _) in enumerate(part)]  # per sequence: probe v (L, P), or None
        for name, f in full.items():
            pred = f(truth, u)
            l1_err = np.abs(pred - truth).sum(axis=(2, 3, 4))  # (S, L)
            errs[name]["rel"][rows] = l1_err / l1
            errs[name]["fluct"][rows] = l1_err / l1_fluct
            errs[name]["probe"][rows] = _probe_errors(pred, v_truth, part, truth_stats.samplers,
                                                      truth_stats.probe_scale, ch)
            if s0 == 0 and name in sample_from:  # the first sequence, for the animation
                sample = sample or {"truth": truth[0], "u": u[0].numpy(), "pred": {}, "channels": ch,
                                    "extent": episodes[part[0][0]].extent, "start": part[0]}
                sample["pred"][name] = pred[0]
        truth_view = truth[:, n_c + 1: n_c + t_c + 1]  # (S, T, C, H, W): the steps the MPC predicts
        for name, f in view.items():
            pred = f(truth, u)
            if pred is None:
                continue
            pred = pred[:, 1:]
            v_view = [None if v is None else v[n_c + 1: n_c + t_c + 1] for v in v_truth]
            control_errors[name]["probe"][rows] = _probe_errors(pred, v_view, part, truth_stats.samplers,
                                                                truth_stats.probe_scale, ch)
            if readout is not None:
                control_errors[name]["lift"][rows] = readout.error(pred, truth_view)
    return errs, control_errors, sample


def check_max_radius(max_radius: float | None) -> None:
    """Refuse an eigenvalue clip that is not a finite number >= 0 (None: each model's own)."""
    if max_radius is not None and not (np.isfinite(max_radius) and max_radius >= 0):
        raise ConfigError(f"max_radius = {max_radius} must be a finite number >= 0 (0: no eigenvalue clip, 1: clip to "
                          "the unit circle)")


@dataclass(frozen=True)
class Evaluation:
    """What ``evaluate`` returns: per-step errors of every predictor and their summaries.

    Summaries are keyed by predictor, then by horizon h as a string (steps 1..h): rel_err_mean,
    rel_err_max, fluct_err_mean, fluct_err_max, fluct_err_ci90, probe_err_mean, independent.
    ``to_dict()`` is the JSON part (summary.json of ``koop evaluate``); the arrays stay here."""

    errors: dict  # name -> {rel, fluct, probe: (S, L)} per sequence and step
    summary: dict  # name -> horizon -> statistics, over all sequences
    table: dict  # name -> table step -> {rel_err, fluct_err}
    horizons: list[int]  # the eval.horizons the data are long enough for
    sequences: int
    length: int  # frames per sequence: the longest horizon + 1
    history: dict[str, int]  # name -> steps each predictor fits on (0: none)
    sample: dict | None  # the first sequence: truth, inputs and the models' predictions (animation)
    starts: list[tuple[int, int]]  # (episode, first frame) per sequence
    kinds: list[str]  # per sequence: the episode's signal kind
    by_kind: dict  # kind -> {summary, table, sequences, independent_sequences, control}
    control: dict  # the MPC's view: name -> {probe_err_mean, lift_err_mean}
    control_errors: dict  # name -> {probe, lift: (S, T)}
    control_protocol: dict | None  # its settings (None: sequences too short for it)
    independent_sequences: dict[str, int]  # horizon -> frame-disjoint blocks
    mean_field_from: str | None  # where the mean-field predictor's field came from
    max_radius: dict[str, float | None]  # name -> the eigenvalue clip it predicted with (None: not a model)
    seen: dict[str, int] = field(default_factory=dict)  # name -> the last frame whose truth it uses (``last_seen``)

    def to_dict(self) -> dict:
        return {"models": self.summary, "table": self.table, "sequences": self.sequences, "history": self.history,
                "last_seen": self.seen,
                "independent_sequences": self.independent_sequences, "mean_field_from": self.mean_field_from,
                "horizons": self.horizons, "max_radius": self.max_radius,
                "by_kind": {k: {kk: v[kk] for kk in ("summary", "sequences", "independent_sequences", "control")}
                            for k, v in self.by_kind.items()},
                "control": self.control, "control_protocol": self.control_protocol}


def evaluate(models: dict[str, DynamicsModel], episodes: list[EpisodeArrays], cfg: EvalConfig,
             chunk: int = 4, references: bool = True, oracles: dict | None = None,
             max_radius: float | None = None) -> Evaluation:
    """Errors of every model on the same test sequences; returns per-step arrays and the summaries.

    The steps: ``protocol`` (the sequences), ``truth_statistics`` (mean field, probe scales),
    ``predictors`` (models, references, oracles, the MPC's view), ``score``, then the summaries
    (all sequences, per signal kind, and the count of frame-disjoint ones).
    ``oracles``: name -> f(truth (S, L, C, H, W), u (S, L)) -> prediction, scored beside the
    models; they may read the whole sequence (bounds of what a model could reach, ``learn.limits``).
    ``max_radius``: the eigenvalue clip of every model's A (None: each model's own).
    """
    check_max_radius(max_radius)
    proto = protocol(models, episodes, cfg)
    truth_stats = truth_statistics(episodes, proto.ranges)
    readout = lift_readout(episodes, proto.ranges) if proto.control else None
    refs, mean_source = (reference_predictors(models, truth_stats.mean_field[0], cfg.history) if references
                         else ({}, None))
    full, view = predictors(models, refs, oracles, proto, max_radius)
    errs, control_errors, sample = score(episodes, proto, truth_stats, full, view, readout, set(models), chunk)
    starts, horizons, length = proto.starts, proto.horizons, proto.length
    kinds = [episodes[e].signal or "unknown" for e, _ in starts]
    ref_history = {n: (0 if n == "mean_field" else cfg.history) for n in refs}  # the references' own frames
    seen = {**{name: last_seen(m, proto.history[name]) for name, m in models.items()}, **ref_history}
    summary, table = _summarise(errs, np.ones(len(starts), bool), horizons, cfg.table_steps, length, starts, seen)
    by_kind = {}
    for k in sorted(set(kinds)):
        mask = np.array([kk == k for kk in kinds])
        kind_starts = [st for st, kk in zip(starts, kinds) if kk == k]
        s_k, t_k = _summarise(errs, mask, horizons, cfg.table_steps, length, starts, seen)
        by_kind[k] = {"summary": s_k, "table": t_k, "sequences": int(mask.sum()),
                      "independent_sequences": {str(h): n_blocks(blocks(kind_starts, h + 1)) for h in horizons},
                      "control": _control_summary(control_errors, mask)}
    # sequences whose frames do not overlap: an honest count of independent samples per horizon
    independent = {str(h): n_blocks(blocks(starts, h + 1)) for h in horizons}
    clip = {name: (None if not hasattr(m, "max_radius") else m.max_radius if max_radius is None else max_radius)
            for name, m in models.items()}
    return Evaluation(
        errors=errs, summary=summary, table=table, horizons=horizons, sequences=len(starts), length=length,
        history={**proto.history, **ref_history,
                 **{n: length - 1 for n in (oracles or {})}},
        sample=sample, starts=starts, kinds=kinds, by_kind=by_kind,
        control=_control_summary(control_errors, np.ones(len(starts), bool)), control_errors=control_errors,
        control_protocol={"history": proto.n_c, "horizon": proto.t_c, "probe": "decoded, then sampled bilinearly",
                          "lift": "linear read-out of C_L from the decoded frame (learn.evaluate.LiftReadout)",
                          "lift_readout_r2": None if readout is None else readout.r2} if proto.control else None,
        independent_sequences=independent, mean_field_from=mean_source, max_radius=clip, seen=seen)


def _numpy(x: torch.Tensor | None) -> np.ndarray | None:
    return None if x is None else x.cpu().numpy()


def _probe_errors(pred, vt, part, samplers, probe_scale, ch) -> np.ndarray:
    """(S, T) mean over probes |v^ - v| / rms(v'), NaN where the data have no probes."""
    out = np.full(pred.shape[:2], np.nan)
    for j, (e, _) in enumerate(part):
        if vt[j] is not None:
            out[j] = (np.abs(samplers[e](y_velocity(pred[j], ch)) - vt[j]) / probe_scale[e]).mean(-1)
    return out


def blocks(starts: list[tuple[int, int]], length: int) -> np.ndarray:
    """Block label per sequence (in the order of ``starts``): sequences of ``length`` frames taken
    by start within each episode, a new block wherever one shares no frame with the block before;
    the number of blocks (``n_blocks``) is the greedy count of frame-disjoint sequences."""
    labels = np.zeros(len(starts), int)
    block, last = -1, {}
    for j in sorted(range(len(starts)), key=lambda j: starts[j]):
        e, s = starts[j]
        if s >= last.get(e, -10**9):
            block, last[e] = block + 1, s + length
        labels[j] = block
    return labels


def n_blocks(labels: np.ndarray) -> int:
    """The number of blocks of ``blocks`` labels (0 for no sequence): the count of independent samples."""
    return int(labels.max() + 1) if len(labels) else 0


def bootstrap_ci(values: np.ndarray, labels: np.ndarray, level: float = 0.9, draws: int = 2000,
                 seed: int = 0) -> tuple[float, float]:
    """``level`` interval of the mean of ``values`` (N,), resampling the blocks ``labels`` (N,) with
    replacement (each draw: as many blocks as there are, the mean over their sequences)."""
    ids, inv = np.unique(labels, return_inverse=True)
    sums, counts = np.bincount(inv, weights=values), np.bincount(inv).astype(float)
    if len(ids) < 2:
        m = float(values.mean())
        return m, m
    pick = np.random.default_rng(seed).integers(0, len(ids), size=(draws, len(ids)))  # (draws, blocks)
    means = sums[pick].sum(1) / counts[pick].sum(1)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


def _summarise(errs: dict, mask: np.ndarray, horizons: list[int], table_steps, length: int,
               starts: list[tuple[int, int]], seen: dict[str, int] | None = None) -> tuple[dict, dict]:
    """Per model: horizon summaries over steps 1..h (with the block-bootstrap interval) and the
    single-step table, over the sequences ``mask``. With ``seen`` (name -> s, ``last_seen``) also the
    fluctuation error over the h steps after the last frame the prediction uses, steps s + 1..s + h
    (``ahead_fluct_mean``, ``ahead_fluct_ci90``, ``ahead_from`` = s), where the sequence holds them: the
    horizon counted from each model's own newest frame, so that a filter that sees 32 frames and a
    global model that sees one are compared at the same lead times."""
    summary, table = {}, {}
    picked = [st for st, m in zip(starts, mask) if m]
    labels = {h: blocks(picked, h + 1) for h in horizons}
    for name, e in errs.items():
        mean = {k: v[mask].mean(0) for k, v in e.items()}  # (L,) across-sequence means
        steps = [t for t in table_steps if t < length] or [length - 1]  # the last step if none fits
        table[name] = {str(t): {"rel_err": float(mean["rel"][t]), "fluct_err": float(mean["fluct"][t])}
                       for t in steps}
        summary[name] = {}
        for h in horizons:
            rel, fluct, probe = (mean[k][1: h + 1] for k in ("rel", "fluct", "probe"))
            per_seq = {k: e[k][mask][:, 1: h + 1].mean(1) for k in ("rel", "fluct")}  # (S,) the sequence's mean
            summary[name][str(h)] = {"rel_err_mean": float(rel.mean()), "rel_err_max": float(rel.max()),
                                     "fluct_err_mean": float(fluct.mean()), "fluct_err_max": float(fluct.max()),
                                     "probe_err_mean": float(np.mean(probe)), "probe_err_max": float(np.max(probe)),
                                     "rel_err_ci90": bootstrap_ci(per_seq["rel"], labels[h]),
                                     "fluct_err_ci90": bootstrap_ci(per_seq["fluct"], labels[h]),
                                     "independent": n_blocks(labels[h])}
            s0 = (seen or {}).get(name)
            if s0 is not None and s0 + h <= length - 1:
                ahead = e["fluct"][mask][:, s0 + 1: s0 + h + 1]  # (S, h)
                summary[name][str(h)].update({"ahead_fluct_mean": float(ahead.mean(0).mean()), "ahead_from": s0,
                                              "ahead_fluct_ci90": bootstrap_ci(ahead.mean(1), labels[h])})
    return summary, table


def _control_summary(control_errors: dict, mask: np.ndarray) -> dict:
    """Per predictor: mean over the MPC horizon's steps and the sequences of the probe and lift errors."""
    out = {}
    for name, e in control_errors.items():
        if np.isnan(e["probe"][mask]).all() and np.isnan(e["lift"][mask]).all():
            continue
        out[name] = {f"{k}_err_mean": float(np.nanmean(v[mask])) if not np.isnan(v[mask]).all() else None
                     for k, v in e.items()}
    return out


def ci_text(e: dict, key: str = "fluct_err", unit: str = "", count: bool = True) -> str:
    """'36.6 [33.0, 40.1] (n 12)': the mean in %, its block-bootstrap 90 % interval and the
    independent count; ``unit`` ' %' after the mean, ``count`` False leaves the count out."""
    lo, hi = e.get(f"{key}_ci90", (None, None))
    ci = f" [{100 * lo:.1f}, {100 * hi:.1f}]" if lo is not None else ""
    n = f" (n {e['independent']})" if count and "independent" in e else ""
    return f"{100 * e[f'{key}_mean']:.1f}{unit}{ci}{n}"


def clip_text(clip: dict) -> str:
    """'koopman |lambda| <= 1, dmd off' from model name -> max_radius (None: not a linear model)."""
    return ", ".join(f"{k} {'|lambda| <= %g' % v if v else 'off'}" for k, v in clip.items() if v is not None)


def table_markdown(result: Evaluation) -> str:
    """The results as markdown: the headline (fluctuation error, mean over steps 1..h) beside the
    paper's relative error, for all sequences and per signal kind, then the MPC's view."""
    def block(summary: dict, table: dict) -> list[str]:
        hs = result.horizons
        steps = list(next(iter(table.values())))
        h0 = hs[0]
        head = (["model", "history"] + [f"fluct 1..{h} [90 % CI] (n)" for h in hs]
                + [f"fluct, the {h0} steps after its last seen frame s [90 % CI] (s)"]
                + [f"probe v 1..{h}" for h in hs] + [f"paper rel. {t}" for t in steps])
        rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for name in summary:
            cells = [name, str(result.history[name])]
            cells += [ci_text(summary[name][str(h)]) for h in hs]
            a = summary[name][str(h0)]
            cells += [f"{ci_text(a, 'ahead_fluct', count=False)} ({a['ahead_from']})" if "ahead_fluct_mean" in a else "-"]
            cells += [f"{summary[name][str(h)]['probe_err_mean']:.3f}" for h in hs]
            cells += [f"{100 * table[name][t]['rel_err']:.3g}" for t in steps]
            rows.append("| " + " | ".join(cells) + " |")
        return rows

    ind = lambda d: ", ".join(f"{h}: {n}" for h, n in d.items())
    out = ["Errors in % (fluct: L1(x^ - x) / L1(x - x_mean), mean over steps 1..h - the headline; probe v: "
           "mean |v^ - v| / rms(v') at the probes, same steps; paper rel.: L1(x^ - x) / L1(x) at single steps, "
           "the paper's metric, which the constant mean field already scores ~0.2 % on)."]
    if any(v is not None for v in result.max_radius.values()):
        out.append(f"Eigenvalue clip at prediction: {clip_text(result.max_radius)}.")
    out += ["", f"## All test sequences: {result.sequences} (frame-disjoint per horizon: "
            f"{ind(result.independent_sequences)})", ""]
    out += block(result.summary, result.table)
    for kind, r in result.by_kind.items():
        if len(result.by_kind) < 2:
            break
        out += ["", f"## {kind}: {r['sequences']} sequences (frame-disjoint: {ind(r['independent_sequences'])})", ""]
        out += block(r["summary"], r["table"])
    proto = result.control_protocol
    if proto:
        kinds = [k for k in result.by_kind if len(result.by_kind) > 1]
        head = ["model"] + [f"{q} ({k})" for k in ["all", *kinds] for q in ("probe v", "lift")]
        out += ["", f"## The MPC's view: A from {proto['history']} steps, then {proto['horizon']} steps from the "
                "newest frame under the recorded inputs", "",
                f"Probe v: {proto['probe']}; lift: {proto['lift']}, error |C_L^ - C_L| / std(C_L) "
                + (f"(the read-out explains {100 * proto['lift_readout_r2']:.1f} % of the C_L variance of the true "
                   "frames)." if proto["lift_readout_r2"] is not None else "(no C_L in the data)."), "",
                "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        fmt = lambda v: "-" if v is None else f"{v:.3f}"
        for name in result.control:
            cells = [name]
            for k in ["all", *kinds]:
                view = (result.control if k == "all" else result.by_kind[k]["control"]).get(name, {})
                cells += [fmt(view.get("probe_err_mean")), fmt(view.get("lift_err_mean"))]
            out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def write_errors_csv(result: Evaluation, path: Path) -> Path:
    """errors.csv: t, error_<m>_mean, error_<m>_std, fluct_<m>_mean, fluct_<m>_std, probe_<m>_mean, probe_<m>_std."""
    cols, data = ["t"], [np.arange(result.length)]
    for name, e in result.errors.items():
        for key, label in (("rel", "error"), ("fluct", "fluct"), ("probe", "probe")):
            cols += [f"{label}_{name}_mean", f"{label}_{name}_std"]
            data += [e[key].mean(0), e[key].std(0)]
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for row in zip(*data):
            w.writerow([int(row[0])] + [f"{x:.6g}" for x in row[1:]])
    return path


def error_figures(result: Evaluation, folder: Path, title: str = "") -> list[Path]:
    """The paper's figures: mean relative error with shaded std per horizon, plus the fluctuation error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    seen = result.seen or result.history  # the last frame whose truth each prediction uses (``last_seen``)
    for h in result.horizons:
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.3), dpi=150)
        t = np.arange(h + 1)
        for k, (name, e) in enumerate(result.errors.items()):
            for ax, key, scale in ((axes[0], "rel", 100), (axes[1], "fluct", 100)):
                m, s = e[key].mean(0)[: h + 1] * scale, e[key].std(0)[: h + 1] * scale
                ax.plot(t, m, color=f"C{k}", label=name)
                ax.fill_between(t, np.maximum(m - s, 0), m + s, color=f"C{k}", alpha=0.25, lw=0)
        axes[0].set_ylabel("relative error [%]")
        axes[0].set_title("$L_1(\\hat x-x)\\,/\\,L_1(x)$", fontsize=10)
        axes[1].set_ylabel("fluctuation error [%]")
        axes[1].set_title("$L_1(\\hat x-x)\\,/\\,L_1(x-\\bar x)$", fontsize=10)
        for ax in axes:
            for n in sorted(set(seen.values())):  # the last frame each prediction uses
                ax.axvline(n, color="0.5", ls=":", lw=0.8)
            ax.set_xlabel("time step")
            ax.set_xlim(0, h)
            ax.set_ylim(bottom=0)
            ax.grid(alpha=0.3)
        axes[0].legend()
        fits = ", ".join(f"{k} {n}" for k, n in seen.items())
        # wrapped: with many models the line is wider than the figure and its ends were cut off
        fig.suptitle(textwrap.fill(f"{title} {h}-step prediction, {result.sequences} sequences "
                                   f"(last frame seen: {fits})".strip(), 100), fontsize=10)
        fig.tight_layout()
        p = folder / f"error_{h}.png"
        paths.append(save_figure(fig, p))
    return paths


def prediction_gif(result: Evaluation, path: Path, fps: int = 10) -> Path:
    """Predicted (each model) beside true vorticity for the first test sequence."""
    sample = result.sample
    ch, ext = sample["channels"], sample["extent"]
    panels = [("truth", vorticity_of(sample["truth"], ch, ext))]
    panels += [(name, vorticity_of(p, ch, ext)) for name, p in sample["pred"].items()]
    fit = min(result.history.values())
    captions = [f"step {i} ({'fit' if i <= fit else 'prediction'}), u = {sample['u'][i]:+.2f}"
                for i in range(len(panels[0][1]))]
    return field_gif(panels, ext, captions, path, fps=fps, scale=2)
