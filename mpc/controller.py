"""MPC over a learned linear latent model, as an episode policy (the P-law: ``taichi_cfd.policy``).

Both see only what ``taichi_cfd.episode.Observation`` carries (a snapshot on the
observation grid, probe velocities, forces) and return u = Omega D / U for the next interval.

MPC, every interval k (Morton et al. 2018 and their published code, sisl/deep_flow_control; docs/control.md):

    c_k = g(x_k)                                 encode the newest snapshot      (k,)
    A   = ridge LS on (c_{j+1} - B u_j) vs c_j   over the last ``history`` transitions
    U*  = argmin QP(A, B, c_k, c_goal)           condensed, |u| <= u_max        (T,)
    u_k = U*_0                                   (u = 0 while the buffer fills, or when the QP fails)

A nonlinear model (``linearise``: DMD on time delays with mean-field terms) is linearised at the newest
state s_k and the last input u_{k-1} instead of refitting A: s_{t+1} ~ A_k s_t + B_k u_t + e_k over the horizon,
e_k = f(s_k, u_{k-1}) - A_k s_k - B_k u_{k-1}, the condensed QP rebuilt for (A_k, B_k) every interval.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from learn.linear import clip_spectral_radius, fit_a
from learn.model import folded
from mpc.config import MPCConfig, dithered
from mpc.qp import BoxQP, input_weight, qp_parts, riccati_terminal, terminal_parts
from taichi_cfd.errors import ControlError
from taichi_cfd.policy import Observation, Policy



def require_linear(model) -> None:
    """Refuse a model MPC cannot plan on: neither linear latent dynamics nor a map it can linearise
    (``linearise``: the delay model with mean-field terms, ``learn.hankel``), or no inputs."""
    if not model.linear_dynamics and not callable(getattr(model, "linearise", None)):
        raise ControlError(f"model kind {getattr(model, 'name', '?')!r} has no linear latent dynamics "
                           "c_{t+1} = A c_t + B u_t (the VBF's transitions are state-dependent mixtures): "
                           "use a koopman, takeishi or dmd model for MPC")
    if model.input_matrix() is None:
        raise ControlError(f"the {model.name} model was trained without inputs (model.forced = false): "
                           "train it on forced data with model.forced = true")


def decoder_metric(model, c: np.ndarray, rel_step: float = 1e-3, columns: np.ndarray | None = None,
                   symmetric_weight: float = 1.0) -> np.ndarray:
    """Q = J'J (k, k), J (D, k) the Jacobian of the normalised decoded field (the training loss's
    units, D = C H W values) at the latent c, by central differences of step rel_step (1 + |c|):
    |dc|_Q is the size of the field change dc decodes to (Q = I for DMD's orthonormal POD modes).
    ``columns`` (W,) bool: count only those columns of the observation grid (the wake, ``wake_columns``).
    ``symmetric_weight`` w != 1: Q = J'(P_a + w P_s)J, the field change's mirror-symmetric part about y = 0
    weighed by w (``learn.symmetry.parity_metric``)."""
    c = np.asarray(c, float)
    h = rel_step * (1.0 + float(np.linalg.norm(c)))
    pm = np.concatenate([c + h * np.eye(len(c)), c - h * np.eye(len(c))])  # (2k, k)
    with torch.inference_mode():
        z = model.norm.apply(model.decode(torch.from_numpy(pm).float())).double()  # (2k, C, H, W)
        if columns is not None:
            z = z[..., torch.from_numpy(np.asarray(columns, bool))]
    jac = ((z[:len(c)] - z[len(c):]) / (2 * h)).numpy()  # (k, C, H, W'): row i = dz / dc_i
    if symmetric_weight != 1.0:
        from learn.symmetry import check_extent, parity_metric

        obs = model.meta.get("observation", {})
        check_extent(float(obs.get("y_min", 0.0)), float(obs.get("y_max", 1.0)))
        return parity_metric(jac, model.meta["channels"], symmetric_weight)
    jac = jac.reshape(len(c), -1)  # (k, D)
    return jac @ jac.T


def frame_encoder(model, frame: np.ndarray, rtol: float = 1e-4):
    """x (C, H, W) physical -> c (k,) float64, one frame at a time, for the MPC's every interval.

    A network model's encoder runs as ``learn.model.folded`` makes it (each BatchNorm after a
    convolution folded into it), its normalisation applied first: about a quarter less time a frame
    than ``model.encode`` (docs/control.md, "The controller's time"). The folded encoder must agree
    with ``model.encode`` on ``frame`` (the goal) to ``rtol`` of 1 + |c| (fp32 round-off: folding
    reorders the sums); otherwise, and for models without a network encoder (DMD: one matrix product),
    ``model.encode`` itself. Returns (encoder, folded: bool)."""
    def plain(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return model.encode(torch.from_numpy(np.asarray(x, np.float32))[None])[0].double().numpy()

    net = getattr(model, "net", None)
    if net is None or not isinstance(getattr(net, "encoder", None), torch.nn.Module):
        return plain, False
    encoder, norm = folded(net.encoder), model.norm

    def fast(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return encoder(norm.apply(torch.from_numpy(np.asarray(x, np.float32))[None]))[0].double().numpy()

    ref = plain(frame)
    if not np.allclose(fast(frame), ref, rtol=0, atol=rtol * (1 + np.linalg.norm(ref))):
        return plain, False
    return fast, True


def disturbance_estimate(latents: np.ndarray, inputs: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """d (k,): the mean one-step residual c_{j+1} - A c_j - B u_j over latents (n + 1, k), inputs (n,)."""
    return (latents[1:] - latents[:-1] @ a.T - np.outer(inputs, b)).mean(0)


def wake_columns(x_min: float, x_max: float, nx: int, x_from: float) -> np.ndarray | None:
    """(nx,) bool: the observation columns at x >= x_from (D), or None (every column) when x_from <= x_min."""
    if not x_from > x_min:
        return None
    cols = np.linspace(x_min, x_max, nx) >= x_from
    if not cols.any():
        raise ControlError(f"mpc.metric_x_min = {x_from} lies beyond the observation window's x_max = {x_max}: "
                           "lower it, or leave it at its default (the whole window)")
    return cols


class MPCPolicy(Policy):
    """MPC with the latent model ``model`` towards ``goal`` (C, H, W) in physical units; ``extent``
    (x_min, x_max) of the observation grid, for ``mpc.metric_x_min``."""

    columns = ("qp_ms", "controller_ms", "qp_ok", "cost", "iterations")

    def __init__(self, model, goal: np.ndarray, cfg: MPCConfig, warm_start: bool = True,
                 extent: tuple[float, float] | None = None):
        require_linear(model)
        self.model, self.cfg, self.warm_start = model, cfg, warm_start
        self.b = model.input_matrix().detach().double().numpy()
        self.b = self.b.reshape(-1)  # (n,): n = k, or a delay model's state size (learn.hankel)
        self._encode, self.folded = frame_encoder(model, goal)
        c_goal = self._encode(goal)  # (k,)
        cols = None
        if cfg.metric_x_min > -1e9:
            if extent is None:
                raise ControlError("mpc.metric_x_min needs the observation grid's x extent")
            cols = wake_columns(extent[0], extent[1], np.shape(goal)[-1], cfg.metric_x_min)
        self.q = (decoder_metric(model, c_goal, columns=cols, symmetric_weight=cfg.symmetric_weight)
                  if cfg.scale == "field" else None)  # (k, k) or I
        k = len(c_goal)
        self.weight = input_weight(self.b[:k], cfg.r, cfg.scale, self.q)  # R, priced on the latent's B
        self.nonlinear = not model.linear_dynamics  # planned on its linearisation at every interval (``linearised``)
        self.delayed = hasattr(model, "goal_state")  # the plan runs on the model's delay state s (n,)
        if self.delayed:  # goal: c at every delay; Q weighs the newest latent only
            self.c_goal = model.goal_state(torch.from_numpy(c_goal)).numpy()
            q = np.zeros((len(self.b), len(self.b)))
            q[:k, :k] = np.eye(k) if self.q is None else self.q
            self.q = q
        else:
            self.c_goal = c_goal
        self.qp = BoxQP(cfg.horizon, cfg.u_max, cfg.plugin, cfg.tol)
        self.latents = np.zeros((0, k))  # the last history + 1 latents
        self.inputs = np.zeros(0)  # the inputs after each of them
        self.prev = np.zeros(cfg.horizon)  # the last QP solution, for the warm start
        self._qp_of: tuple[np.ndarray, tuple] | None = None  # (A, (H, L, l, D)): the QP's parts while A stays
        self.failures: list[tuple[int, str]] = []
        # A model whose A is global (``fixed_dynamics``: DMD, DMD on time delays, Deep Koopman with its learned A)
        # under its own fit: A does not depend on the buffer, so it is formed and its QP condensed here, once - the
        # setup of a fixed linear MPC (``setup_ms``) - not at the first interval (55 - 110 ms there for a 278-state
        # delay model) nor again at every one
        self._fixed_a: np.ndarray | None = None
        self.setup_ms = 0.0
        if cfg.refit == "model" and getattr(model, "fixed_dynamics", False):
            t0 = time.perf_counter()
            self._fixed_a = self._fit(np.zeros((cfg.history + 1, k)), np.zeros(cfg.history))
            self._parts(self._fixed_a)
            self.setup_ms = 1e3 * (time.perf_counter() - t0)
        elif cfg.terminal:
            raise ControlError(f"mpc.terminal = true needs one global A to solve the Riccati equation on: the "
                               f"{model.name} model with mpc.refit = {cfg.refit!r} refits A every interval (use "
                               "DMD, DMD on time delays or Deep Koopman with model.global_a, and mpc.refit = \"model\")")

    def refit(self, latents: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """A (k, k) from latents (n + 1, k) and inputs (n,) by the model's fit with the MPC's ridge (a global A: the
        one formed at construction)."""
        return self._fit(latents, inputs) if self._fixed_a is None else self._fixed_a

    def _fit(self, latents: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            c = torch.from_numpy(latents).float()[None]
            u = torch.from_numpy(inputs).float()[None]
            if self.cfg.refit == "window":  # ridge LS of (c_{t+1} - B u_t) on c_t, whatever A the model has
                b = self.model.input_matrix().detach().to(c).reshape(-1, 1)
                a = fit_a(c, u[:, :, None], b, ridge=self.cfg.ridge)
                if self.cfg.max_radius > 0:
                    a = clip_spectral_radius(a, self.cfg.max_radius)
                return a[0].double().numpy()
            # the [mpc] clip, never the model's own default (model.max_radius)
            dyn = self.model.fit_dynamics(c, u, ridge=self.cfg.ridge, max_radius=self.cfg.max_radius)
        return dyn.a[0].double().numpy()

    def states(self) -> tuple[np.ndarray, np.ndarray]:
        """The plan's states over the buffer (m + 1, n) and the inputs after each but the last (m,): the
        latents themselves, or a delay model's states from its d-th latent on (m = history - d)."""
        inputs = self.inputs[-(len(self.latents) - 1):]
        if not self.delayed:
            return self.latents, inputs
        d = self.model.delays
        with torch.inference_mode():
            c, u = torch.from_numpy(self.latents), torch.from_numpy(inputs)
            s = np.stack([self.model.state(c[: j + 1], u[:j]).numpy() for j in range(d, len(c))])
        return s, inputs[d:]

    def newest(self) -> np.ndarray:
        """The plan's initial state (n,): the newest latent, or a delay model's state at it (``states()[0][-1]``)."""
        if not self.delayed:
            return self.latents[-1]
        inputs = self.inputs[-(len(self.latents) - 1):]
        with torch.inference_mode():
            return self.model.state(torch.from_numpy(self.latents), torch.from_numpy(inputs)).numpy()

    def problem(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H (T, T), g (T,)): the condensed QP of this interval, from the buffer and the model's A (k, k)."""
        cfg = self.cfg
        if cfg.disturbance:  # every state of the buffer, for the estimate; the plan starts from the newest
            states, inputs = self.states()
            c0 = states[-1]
        else:
            c0 = self.newest()
        h, lin, off, dist = self._parts(a)
        g = lin @ c0 + off  # condense's g: g = L c_0 + l (+ D d, offset-free)
        if cfg.disturbance:  # d: the model's mean one-step residual over the buffer
            g = g + dist @ disturbance_estimate(states, inputs, a, self.b)
        return h, g

    def _parts(self, a: np.ndarray) -> tuple:
        """(H, L, l, D) of ``mpc.qp.qp_parts``: they depend on A alone (B, Q, R, the goal are fixed), so they are
        kept while A stays (a global A: the same array every interval)."""
        if self._qp_of is None or not (a is self._qp_of[0] or np.array_equal(a, self._qp_of[0])):
            cfg = self.cfg
            parts = qp_parts(a, self.b, self.c_goal, cfg.horizon, self.weight, self.q, cfg.rate, cfg.track)
            if cfg.terminal:  # + (x_T - goal)' P (x_T - goal), P the model's infinite-horizon cost-to-go
                q = cfg.track * (np.eye(len(self.b)) if self.q is None else self.q)  # the stage cost's Q
                try:  # x_T already carries the stage cost's Q: P - Q closes the horizon
                    p_term = riccati_terminal(a, self.b, q, self.weight) - q
                except ValueError as e:
                    raise ControlError(f"mpc.terminal = true: {e}; set mpc.terminal = false") from None
                term = terminal_parts(a, self.b, self.c_goal, cfg.horizon, p_term)  # c_goal: the whole state's
                parts = tuple(x + y for x, y in zip(parts, term))
            self._qp_of = (a, parts)
        return self._qp_of[1]

    def linearised(self) -> tuple[np.ndarray, np.ndarray]:
        """(H (T, T), g (T,)) of this interval for a nonlinear model: A_k, B_k its Jacobians at the newest state s_k
        and the last input (``model.linearise``), the offset e_k = f(s_k, u_{k-1}) - A_k s_k - B_k u_{k-1} held as a
        constant disturbance over the horizon (``qp_parts``' D), plus, offset-free (``mpc.disturbance``), the model's
        mean one-step residual over the buffer."""
        cfg = self.cfg
        s0, u_ref = self.newest(), float(self.inputs[-1]) if len(self.inputs) else 0.0
        a, b, nxt = self.model.linearise(s0, u_ref)
        e = nxt - a @ s0 - b * u_ref
        if cfg.disturbance:
            states, inputs = self.states()
            with torch.inference_mode():
                pred = self.model.step(torch.from_numpy(states[:-1]), torch.from_numpy(inputs)).numpy()
            e = e + (states[1:] - pred).mean(0)
        out = self.latents.shape[1] if self.delayed else None  # Q weighs the newest latent of a delay state alone
        h, lin, off, dist = qp_parts(a, b, self.c_goal, cfg.horizon, self.weight, self.q, cfg.rate, cfg.track, out)
        return h, lin @ s0 + off + dist @ e

    def plan(self, a: np.ndarray | None):
        """The QP's solution this interval: on A (k, k), or (None) on a nonlinear model's linearisation."""
        u0 = np.append(self.prev[1:], self.prev[-1]) if self.warm_start else None  # shifted by one
        return self.qp.solve(*(self.linearised() if a is None else self.problem(a)), u0)

    def act(self, obs: Observation) -> tuple[float, dict[str, float]]:
        t0 = time.perf_counter()
        c = self._encode(obs.snapshot)
        n = self.cfg.history
        self.latents = np.vstack([self.latents, c])[-(n + 1):]
        cost = float(np.linalg.norm(c - self.c_goal[: len(c)]))
        u, qp_ms, ok, iters = 0.0, 0.0, float("nan"), 0  # qp_ok NaN: no QP ran (the buffer fills)
        if len(self.latents) == n + 1:  # inputs[-n:] are those after latents[:-1]
            sol = self.plan(None if self.nonlinear else self.refit(self.latents, self.inputs[-n:]))
            qp_ms, iters = sol.ms, sol.iterations
            if sol.ok:
                ok, u, self.prev = 1.0, float(sol.u[0]), sol.u
            else:
                ok = 0.0
                self.prev = np.zeros(self.cfg.horizon)
                self.failures.append((obs.k, sol.status))
        u = dithered(u, obs.k, self.cfg.dither, self.cfg.dither_seed, self.cfg.u_max)  # exploration (0: none)
        self.inputs = np.append(self.inputs, u)[-n:]
        return u, {"qp_ms": qp_ms, "controller_ms": 1e3 * (time.perf_counter() - t0), "qp_ok": ok,
                   "cost": cost, "iterations": float(iters)}

    def state(self) -> dict[str, np.ndarray]:
        return {"latents": self.latents, "inputs": self.inputs, "prev": self.prev}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        if state:
            self.latents, self.inputs, self.prev = state["latents"], state["inputs"], state["prev"]

    def describe(self) -> dict:
        return {"kind": "mpc", "model": self.model.name, **self.cfg.__dict__, "weight": self.weight,
                "folded_encoder": self.folded,
                "b_norm2": float(self.b @ self.b)}
