"""DMD with control on time-delay (Hankel) coordinates of the POD coefficients (``model.kind = 'hdmd'``).

The POD basis is DMD's (``learn.dmd``): a_t = Phi z_t, r modes. With d = ``model.delays`` the state
holds the last d + 1 coefficient vectors and the last d inputs,

    s_t = [a_t, a_{t-1}, .., a_{t-d}, u_{t-1}, .., u_{t-d}]          (n_s = r (d + 1) + d,)

and one global linear map is fitted by ridge least squares (``train.ridge``) over every run of
d + 2 consecutive training frames:

    a_{t+1} = M s_t + b u_t,      [M b] = argmin sum_t ||a_{t+1} - M s_t - b u_t||^2 + lambda ||[M b]||^2.

Written as a linear system in s it is again s_{t+1} = A_s s_t + B_s u_t: the first block row of
A_s is M, the others shift a_t .. a_{t-d+1} and u_{t-1} .. u_{t-d+1} down by one, and B_s is b in
the first block and 1 at u_t's new place. So evaluation and MPC use it like any linear model; the
state at a frame needs the d frames (and inputs) before it, which the history supplies: the
prediction of a sequence starts at its frame d + 1 (frames 1..d + 1 are the encoded truth), and the
MPC starts its plan from the state at its newest frame (``state``). d = 0 is plain DMDc.

With ``model.landau`` = q > 0 the map gains the mean-field terms of the leading coefficients,

    a_{t+1} = M s_t + b u_t + W phi(a_t, u_t),   phi = [rho^2, rho^2 a_1..a_q, u_t a_1..a_q]   (2 q + 1,)

with rho^2 = a_1^2 + a_2^2, the amplitude of the shedding pair: rho^2 a_i is the Landau term that
saturates a growing oscillation on its limit cycle, rho^2 alone the mean-flow shift it drives, and
u a_i lets the input act on the leading modes (a bilinear term). [M b W] is fitted by the same ridge
least squares (the model stays linear in its parameters); the rollout iterates the map, evaluation
uses it like any model, and MPC linearises it at its newest state every interval (``linearise``).
A linear delay model fitted on the same data misses a forced wake's amplitude: on the demo's
held-out forcing its predicted shedding amplitude after 48 - 64 steps lies between half and 1.5
times the truth (docs/learning.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from learn.config import LearnConfig
from learn.data import EpisodeArrays, Normaliser
from learn.dmd import CHUNK, DMDModel, frame_pod
from learn.dynamics import LinearDynamics, ModelError
from learn.files import save_folder
from learn.linear import ridge_fit


def delay_states(c: torch.Tensor, u: torch.Tensor, d: int) -> torch.Tensor:
    """s_t for t = d..n: c (..., n + 1, r), u (..., >= n) -> (..., n + 1 - d, r (d + 1) + d)."""
    n = c.shape[-2] - 1
    blocks = [c[..., d - j: n + 1 - j, :] for j in range(d + 1)]  # a_t, a_{t-1}, .., a_{t-d}
    blocks += [u[..., d - j: n + 1 - j, None].to(c) for j in range(1, d + 1)]  # u_{t-1}, .., u_{t-d}
    return torch.cat(blocks, dim=-1)


def clip_growing(a: torch.Tensor, radius: float) -> torch.Tensor:
    """A (n, n) with each eigenvalue of modulus > ``radius`` scaled onto that circle and the rest of the
    spectrum left alone: A + sum_i (lambda_i' - lambda_i) v_i w_i' / (w_i' v_i), v_i and w_i the right and left
    eigenvectors of a growing (simple) eigenvalue. The same matrix as ``learn.linear.clip_spectral_radius``
    (V diag(lambda') V^-1) wherever V is invertible; a delay state's A_s is defective (its shift blocks are
    nilpotent Jordan chains), so V^-1 does not exist, while the growing eigenvalues' projectors do."""
    lam, v = torch.linalg.eig(a.double())
    grow = (lam.abs() > radius).nonzero().flatten()
    if not len(grow):
        return a
    mu, w = torch.linalg.eig(a.double().T)  # w[:, j]' A = mu_j w[:, j]'
    delta = torch.zeros_like(v)
    for i in grow.tolist():
        wi, vi = w[:, int((mu - lam[i]).abs().argmin())], v[:, i]
        delta += (lam[i] * (radius / lam[i].abs() - 1.0)) * torch.outer(vi, wi) / (wi @ vi)
    return (a.double() + delta.real).to(a.dtype)


def augmented(m: torch.Tensor, b: torch.Tensor, r: int, d: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(A_s (n_s, n_s), B_s (n_s, 1)) of s_{t+1} = A_s s_t + B_s u_t from M (r, n_s) and b (r, 1)."""
    ns = r * (d + 1) + d
    a = torch.zeros(ns, ns, dtype=m.dtype)
    a[:r] = m
    a[r: r * (d + 1), : r * d] = torch.eye(r * d, dtype=m.dtype)  # a_{t-j+1} -> the a_{t-j} block
    if d > 1:  # u_{t-j} -> the u_{t-j-1} place
        a[r * (d + 1) + 1:, r * (d + 1): ns - 1] = torch.eye(d - 1, dtype=m.dtype)
    bs = torch.zeros(ns, 1, dtype=m.dtype)
    bs[:r] = b
    if d > 0:
        bs[r * (d + 1), 0] = 1.0  # u_t becomes u_{(t+1)-1}
    return a, bs


def landau_features(a: torch.Tensor, u: torch.Tensor, q: int) -> torch.Tensor:
    """phi (..., 2 q + 1) = [rho^2, rho^2 a_1..a_q, u a_1..a_q] of coefficients a (..., r) and inputs u (...),
    rho^2 = a_1^2 + a_2^2."""
    rho2 = (a[..., :2] ** 2).sum(-1, keepdim=True)
    return torch.cat([rho2, rho2 * a[..., :q], u[..., None].to(a) * a[..., :q]], dim=-1)


def landau_jacobian(a: torch.Tensor, u: float, q: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(d phi / d a (2 q + 1, r), d phi / d u (2 q + 1,)) of ``landau_features`` at one a (r,) and u."""
    r = a.shape[-1]
    rho2 = float((a[:2] ** 2).sum())
    drho = torch.zeros(r, dtype=a.dtype)
    drho[:2] = 2.0 * a[:2]  # d rho^2 / d a
    eye = torch.eye(q, r, dtype=a.dtype)
    ja = torch.cat([drho[None], rho2 * eye + a[:q, None] * drho[None], u * eye])
    ju = torch.cat([torch.zeros(q + 1, dtype=a.dtype), a[:q]])
    return ja, ju


def shift_state(s: torch.Tensor, nxt: torch.Tensor, u: torch.Tensor, r: int, d: int) -> torch.Tensor:
    """s_{t+1} (..., n_s) from s_t, the new coefficients a_{t+1} (..., r) and u_t (...): a_{t+1} in front, each older
    block and input one place down."""
    ns = s.shape[-1]
    parts = [nxt, s[..., : r * d]]
    if d > 0:
        parts += [u[..., None].to(s), s[..., r * (d + 1): ns - 1]]
    return torch.cat(parts, dim=-1)


def runs(coef: torch.Tensor, episodes: list[EpisodeArrays], frames: list[tuple[int, int]], d: int,
         k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Every run of d + 1 + k consecutive frames among ``frames`` (coefficients ``coef`` (N, r), one row per
    frame): c (P, d + 1 + k, r), a_{t-d} .. a_{t+k}, and u (P, d + k), u_{t-d} .. u_{t+k-1}."""
    pos = {f: j for j, f in enumerate(frames)}
    rows = [(e, i) for e, i in frames if all((e, i + j) in pos for j in range(-d, k + 1))]
    idx = torch.tensor([[pos[(e, i + j)] for j in range(-d, k + 1)] for e, i in rows], dtype=torch.long)
    c = coef[idx.reshape(len(rows), d + 1 + k)]
    u = torch.tensor([[float(episodes[e].u[i + j]) for j in range(-d, k)] for e, i in rows], dtype=torch.float64)
    return c, u.reshape(len(rows), d + k)


def roll(mb: torch.Tensor, c: torch.Tensor, u: torch.Tensor, d: int) -> torch.Tensor:
    """The k-step prediction of every run from its true delay state: mb = [M b] (r, n_s + 1), c (P, d + 1 + k, r),
    u (P, d + k) -> (P, k, r), a_{t+1} .. a_{t+k}; each predicted a enters the next state in place of the truth."""
    k = c.shape[1] - d - 1
    past = [c[:, d - j] for j in range(d + 1)]  # a_t, a_{t-1}, .., a_{t-d}
    pred = []
    for step in range(k):
        ins = u[:, step: step + d + 1].flip(1)  # u_t, u_{t-1}, .., u_{t-d} of this step
        s = torch.cat(past + [ins[:, 1:], ins[:, :1]], dim=1)  # [s_t, u_t] (P, n_s + 1)
        nxt = s @ mb.T
        pred.append(nxt)
        past = [nxt] + past[:-1]
    return torch.stack(pred, dim=1)


def refine(mb: torch.Tensor, train: tuple[torch.Tensor, torch.Tensor], val: tuple[torch.Tensor, torch.Tensor] | None,
           d: int, ridge: float, iters: int) -> tuple[torch.Tensor, dict]:
    """[M b] (r, n_s + 1) refined by L-BFGS (strong Wolfe line search) on the k-step rollout objective

        J(M, b) = 1/P sum_runs 1/k sum_{j=1..k} ||a^_{t+j} - a_{t+j}||^2 + ridge / P ||[M b]||^2,

    which for k = 1 is the one-step ridge objective the fit starts from (so J only falls from there). The
    iterate of the lowest validation rollout error (``val``; without it, J) is returned, with the history."""
    c, u = train
    p = len(c)
    x = mb.detach().contiguous().clone().requires_grad_(True)  # L-BFGS flattens the parameter: row-major
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=1, max_eval=25, history_size=20,
                            line_search_fn="strong_wolfe")  # max_eval: the line search's evaluations per step

    def objective() -> torch.Tensor:
        opt.zero_grad()
        loss = ((roll(x, c, u, d) - c[:, d + 1:]) ** 2).sum(-1).mean() + ridge / p * (x**2).sum()
        loss.backward()
        return loss

    def score(w: torch.Tensor) -> float:
        with torch.no_grad():
            if val is None:
                return float(((roll(w, c, u, d) - c[:, d + 1:]) ** 2).sum(-1).mean())
            return float(((roll(w, val[0], val[1], d) - val[0][:, d + 1:]) ** 2).sum(-1).mean())

    best, best_score, hist = mb.clone(), score(mb), {"train": [], "val": [], "runs": p}
    hist["val"].append(best_score)
    for _ in range(iters):
        hist["train"].append(float(opt.step(objective).detach()))
        hist["val"].append(score(x.detach()))
        if hist["val"][-1] < best_score:
            best, best_score = x.detach().clone(), hist["val"][-1]
    hist["best_iter"] = hist["val"].index(best_score)
    return best, hist


@dataclass
class DelayedDynamics(LinearDynamics):
    """The augmented system from the state at frame d + 1 (``c1``), and the d frames before it."""

    head: torch.Tensor = None  # (B, d, r): the encoded frames 1..d

    def rollout(self, u: torch.Tensor | None, steps: int) -> torch.Tensor:
        """(B, steps, r): the encoded frames 1..d, then the model's from frame d + 1 on."""
        d = self.head.shape[1]
        if steps <= d:
            return self.head[:, :steps]
        r = self.head.shape[2]
        tail = LinearDynamics(self.a, self.b, self.c1).rollout(u[:, d:], steps - d)
        return torch.cat([self.head, tail[..., :r]], dim=1)


@dataclass
class LandauDynamics:
    """The delay model with mean-field terms (``model.landau``) from the state ``s1`` (B, n_s), after the encoded
    frames ``head`` (B, d', r) (d' = d from a history's start; 0 from a newest state, ``restart``)."""

    model: "HankelDMDModel"
    s1: torch.Tensor
    head: torch.Tensor

    def restart(self, s: torch.Tensor) -> "LandauDynamics":
        return LandauDynamics(self.model, s, self.head[:, :0])

    def rollout(self, u: torch.Tensor | None, steps: int) -> torch.Tensor:
        """(B, steps, r): the encoded head frames, then s1's coefficients and the map's from there on under
        u[:, d':] (u[:, j] follows frame j)."""
        d0 = self.head.shape[1]
        if steps <= d0:
            return self.head[:, :steps]
        out, s = [self.s1[:, : self.model.r]], self.s1
        for j in range(steps - d0 - 1):
            s = self.model.step(s, u[:, d0 + j])
            out.append(s[:, : self.model.r])
        return torch.cat([self.head, torch.stack(out, dim=1)], dim=1)


class HankelDMDModel(DMDModel):
    """DMD's basis, fit_new (closed form, saved as a folder) and encode; its own state and dynamics. ``w``
    (r, 2 q + 1): the mean-field terms' weights (``model.landau`` = q; None: the linear delay model)."""

    name = "hdmd"
    history = None  # A and B are global: the history gives the initial state (its first d + 1 frames)

    def __init__(self, modes: torch.Tensor, m: torch.Tensor, b: torch.Tensor, norm: Normaliser,
                 config: LearnConfig, meta: dict, w: torch.Tensor | None = None):
        super().__init__(modes, m, b, norm, config, meta)
        self.m, self.delays, self.r, self.w = m, config.model.delays, modes.shape[0], w
        self.q = 0 if w is None else (w.shape[1] - 1) // 2
        self.a_s, self.b_s = augmented(m.double(), b.double(), self.r, self.delays)
        self.a_s, self.b_s = self.a_s.float(), self.b_s.float()
        # linear: MPC plans on its delay state's A_s, B_s; with the mean-field terms MPC linearises it every interval
        # and no eigenvalue clip applies (the Landau terms are what bound the amplitude)
        self.linear_dynamics = self.fixed_dynamics = w is None
        if w is not None:
            self.max_radius = 0.0
            self.name = "hdmd_mf"  # its rows and files: "DMD, time delays, mean-field terms" (the kind stays hdmd)

    @classmethod
    def fit(cls, config: LearnConfig, episodes: list[EpisodeArrays], frames: list[tuple[int, int]],
            norm: Normaliser, meta: dict, val_frames: list[tuple[int, int]] | None = None) -> "HankelDMDModel":
        """POD of the training frames (episode, index), ridge least squares on every run of d + 2 consecutive
        ones, then (``model.rollout`` = K > 0) the refinement on K-step rollouts (``refine``; the iterate kept
        is the one of the lowest rollout error on ``val_frames``, projected on the same modes)."""
        if not config.model.forced:
            raise ModelError("model.kind = 'hdmd' is a model with inputs: set model.forced = true (or use 'dmd')")
        r, d, k = config.model.latent, config.model.delays, config.model.rollout
        # an episode listed w times (the same arrays, ``load_episodes``): its frames enter the POD once and its
        # runs the fit w times - the data's weight, at the memory of one copy
        first: dict[int, int] = {}  # id of the arrays -> the first index they stand at
        canon = [first.setdefault(id(ep), e) for e, ep in enumerate(episodes)]
        distinct = sorted({(canon[e], i) for e, i in frames})
        modes, energy, coef = frame_pod(episodes, distinct, norm, r)  # (r, D), (N', r)
        row = {f: j for j, f in enumerate(distinct)}
        coef = coef[[row[(canon[e], i)] for e, i in frames]]  # (N, r), one row per frame as listed
        c, u = runs(coef, episodes, frames, d, 1)
        if not len(c):
            raise ModelError(f"no run of {d + 2} consecutive training frames for model.delays = {d}: lower it")
        s = delay_states(c[:, : d + 1], u, d)[:, 0]  # (P, n_s)
        q = config.model.landau
        x = torch.cat([s, u[:, -1:]] + ([landau_features(c[:, d], u[:, -1], q)] if q else []), dim=1)
        y = c[:, -1]
        if config.train.relative > 0:  # rows scaled by sqrt(w_t), w_t = 1 / (|a_t|^2 + f^2 mean|a|^2), mean w = 1
            amp2 = (c[:, d] ** 2).sum(1)  # (P,) |a_t|^2 of the newest coefficients
            w = 1.0 / (amp2 + config.train.relative ** 2 * amp2.mean())
            w = (w / w.mean()).sqrt()[:, None]
            x, y = x * w, y * w
        mb = ridge_fit(x, y, config.train.ridge)  # (r, n_s + 1 [+ 2 q + 1])
        meta = {**meta, "kind": cls.name, "learn_config": config.to_dict(), "pod_energy": energy}
        if q:
            ns = s.shape[1]
            return cls(modes.float(), mb[:, :ns].float(), mb[:, ns: ns + 1].float(), norm, config, meta,
                       w=mb[:, ns + 1:].float())
        if k > 0:
            train = runs(coef, episodes, frames, d, k)
            if not len(train[0]):
                raise ModelError(f"no run of {d + k + 1} consecutive training frames for model.delays = {d} and "
                                 f"model.rollout = {k}: lower them")
            val = None
            if val_frames:
                zv = norm.apply(torch.from_numpy(np.stack([episodes[e].frames[i] for e, i in val_frames])))
                val = runs(zv.flatten(1).double() @ modes.T, episodes, val_frames, d, k)
            mb, meta["rollout_fit"] = refine(mb, train, val if val and len(val[0]) else None, d,
                                             config.train.ridge, config.model.rollout_iters)
        return cls(modes.float(), mb[:, :-1].float(), mb[:, -1:].float(), norm, config, meta)

    @staticmethod
    def selects_on_validation(config: LearnConfig) -> bool:
        """The rollout refinement (``model.rollout`` > 0) keeps the iterate of the lowest validation error."""
        return config.model.rollout > 0

    def one_step_error(self, episodes: list[EpisodeArrays], frames: list[tuple[int, int]]) -> float:
        """Mean squared one-step error on normalised frames, over frames with d predecessors and a successor."""
        d, pos = self.delays, set(frames)
        rows = [(e, i) for e, i in frames if all((e, i + j) in pos for j in range(-d, 2))]
        if not rows:
            return float("nan")
        total = 0.0
        for j in range(0, len(rows), CHUNK):  # in chunks: (d + 1) frames a row would not fit in memory at once
            part = rows[j: j + CHUNK]
            x = torch.from_numpy(np.stack([episodes[e].frames[i - d: i + 1] for e, i in part]))  # (p, d + 1, C, H, W)
            u = torch.from_numpy(np.stack([episodes[e].u[i - d: i + 1] for e, i in part]))  # (p, d + 1)
            x1 = torch.from_numpy(np.stack([episodes[e].frames[i + 1] for e, i in part]))
            s = self.state(self.encode(x), u[:, :-1])  # (p, n_s)
            s1 = self.step(s, u[:, -1])
            total += float(((self.norm.apply(self.decode(s1)) - self.norm.apply(x1)) ** 2).sum())
        return total / (len(rows) * int(np.prod(episodes[0].frames.shape[1:])))

    def step(self, s: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """s_{t+1} (..., n_s) from s_t (..., n_s) and u_t (...): A_s s + B_s u, plus W phi(a_t, u_t) on the newest
        coefficients with the mean-field terms."""
        if self.w is None:
            return s @ self.a_s.T.to(s) + u[..., None].to(s) @ self.b_s.T.to(s)
        nxt = s @ self.m.T.to(s) + u[..., None].to(s) @ self.b.T.to(s)
        nxt = nxt + landau_features(s[..., : self.r], u, self.q) @ self.w.T.to(s)
        return shift_state(s, nxt, u, self.r, self.delays)

    def linearise(self, s: np.ndarray, u: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A (n_s, n_s), B (n_s,), s_{t+1} (n_s,)) at s_t = s (n_s,), u_t = u: the Jacobians of ``step`` and its value,
        float64, so that s_{t+1} ~ s' + A (s_t - s) + B (u_t - u) near there (the MPC's model each interval)."""
        st = torch.from_numpy(np.asarray(s, np.float64))
        a_s, b_s = self.a_s.double(), self.b_s.double()  # copies: M's and b's float32 entries and the shifts' 0 / 1
        nxt = self.step(st[None], torch.tensor([float(u)], dtype=torch.float64))[0]
        if self.w is not None:
            ja, ju = landau_jacobian(st[: self.r], float(u), self.q)
            w = self.w.double()
            a_s[: self.r, : self.r] += w @ ja
            b_s[: self.r, 0] += w @ ju
        return a_s.numpy(), b_s[:, 0].numpy(), nxt.numpy()

    def last_seen(self, history: int) -> int:
        """The delay state of frame d: frames 0..d."""
        return self.delays

    def state(self, c: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The delay state at the newest of latents c (..., >= d + 1, r) after inputs u (..., >= d)
        (u[..., j] follows c[..., j]) -> (..., n_s)."""
        d = self.delays
        n = c.shape[-2] - 1
        return delay_states(c[..., n - d:, :], u[..., n - d: n], d)[..., 0, :]

    def fit_dynamics(self, c: torch.Tensor, u: torch.Tensor | None, ridge: float | None = None,
                     max_radius: float | None = None) -> DelayedDynamics:
        """The global A_s, B_s (nothing refitted; ``ridge`` unused), A_s clipped to ``max_radius``, from the
        state at the history's frame d + 1."""
        d = self.delays
        if u is None:
            raise ModelError("the hdmd model needs the inputs of its history")
        if c.shape[1] < d + 1:
            raise ModelError(f"a history of {c.shape[1]} frames is too short for model.delays = {d}: the delay "
                             f"state needs {d + 1} (raise eval.history / mpc.history, or fit with fewer delays)")
        if self.w is not None:  # nothing to clip: the map is not linear
            return LandauDynamics(self, self.state(c[:, : d + 1], u[:, :d]), head=c[:, :d])
        radius = self.max_radius if max_radius is None else max_radius
        a = (clip_growing(self.a_s, radius) if radius > 0 else self.a_s).expand(c.shape[0], -1, -1)
        return DelayedDynamics(a, self.b_s, self.state(c[:, : d + 1], u[:, :d]), head=c[:, :d])

    def rollout(self, dyn: "DelayedDynamics | LandauDynamics", u: torch.Tensor | None, steps: int) -> torch.Tensor:
        return dyn.rollout(u, steps)

    def input_matrix(self) -> torch.Tensor:
        """B_s (n_s, 1): the input matrix of the delay state (its first r rows: b on the coefficients; with the
        mean-field terms, the linear part's: the MPC prices its input weight on it)."""
        return self.b_s

    def goal_state(self, c: torch.Tensor) -> torch.Tensor:
        """The delay state of a steady goal c (r,): c at every delay, no input."""
        return torch.cat([c.repeat(self.delays + 1), torch.zeros(self.delays, dtype=c.dtype)])

    def decode(self, c: torch.Tensor) -> torch.Tensor:
        """(..., r) coefficients, or (..., n_s) delay states (their newest r), -> (..., C, H, W) physical."""
        z = (c[..., : self.r].float() @ self.modes).reshape(*c.shape[:-1], *self.shape)
        return self.norm.invert(z)

    def save(self, folder: Path) -> Path:
        blob = {"modes": self.modes, "m": self.m, "b": self.b, "norm_mean": torch.from_numpy(self.norm.mean),
                "norm_std": torch.from_numpy(self.norm.std)}
        return save_folder(folder, blob if self.w is None else {**blob, "w": self.w}, self.meta)

    @classmethod
    def from_blob(cls, blob: dict, meta: dict) -> "HankelDMDModel":
        cfg = LearnConfig.from_dict(meta["learn_config"])
        norm = Normaliser(blob["norm_mean"].numpy(), blob["norm_std"].numpy())
        return cls(blob["modes"], blob["m"], blob["b"], norm, cfg, meta, w=blob.get("w"))
