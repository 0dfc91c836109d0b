"""Scratch comparison of one-step least-squares models on a demo's POD coefficients (docs/learning.md,
"Past one global linear A" and "Mean-field terms"): plain DMDc, time delays, a bilinear term a_t u_t, quadratic
terms, powers of the input, the mean-field terms of ``model.landau``.

    python docs/scripts/dmd_variants.py RUN_FOLDER [r] [horizon] [--mean-field]

RUN_FOLDER is a demo's folder (its model_forced/model.json names the training files; campaign_test
holds the held-out steps and feedback episodes). Per model: the fluctuation error of the decoded POD
coefficients in normalised units (field normalisation), mean over steps 1..h from a true start frame,
over every 8th start of both held-out episodes (after 16 frames of history). Not the evaluator's
protocol (koop evaluate): a quick screen of the model class, fitted on the first 85 % of each episode.
"""
import json
import sys

import numpy as np

from learn.data import load_episodes


def features(a, u, t, d, kind):
    """[a_t .. a_{t-d}, u_{t-1} .. u_{t-d}, u_t] and, by kind, a_t u_t, the products of a_t's first q entries,
    u_t^2 and u_t^3 ("input3"), or the mean-field terms of the first q ("landauq": rho^2, rho^2 a_1..a_q,
    u_t a_1..a_q with rho^2 = a_1^2 + a_2^2; "cubicq": the first two of them, no input term)."""
    parts = [a[t - j] for j in range(d + 1)] + [u[t - j:t - j + 1] for j in range(1, d + 1)] + [u[t:t + 1]]
    rho2 = a[t][0] ** 2 + a[t][1] ** 2
    if kind == "input3":
        parts.append(np.array([u[t] ** 2, u[t] ** 3]))
    elif kind.startswith("landau") or kind.startswith("cubic"):
        q = int(kind.removeprefix("landau").removeprefix("cubic"))
        parts += [np.array([rho2]), rho2 * a[t][:q]] + ([u[t] * a[t][:q]] if kind.startswith("landau") else [])
    elif kind == "bilinear":
        parts.append(a[t] * u[t])
    elif kind.startswith("quad"):
        q = int(kind[4:])
        parts.append(np.outer(a[t][:q], a[t][:q])[np.triu_indices(q)])
    return np.concatenate(parts)


def basis(root: str, r: int):
    """The demo's POD basis: (z, the normalised flattened frames; phi, r modes; the training sequences of POD
    coefficients and inputs, the first 85 % of each training episode; the two held-out episodes)."""
    files = json.load(open(f"{root}/model_forced/model.json"))["data"]["files"]
    eps = load_episodes(files)
    cut = [int(round(0.85 * len(ep.frames))) for ep in eps]
    train = np.concatenate([ep.frames[:k] for ep, k in zip(eps, cut)])
    mean = train.mean(0)
    std = np.sqrt(((train - mean) ** 2).mean(axis=(0, 2, 3)))
    z = lambda fr: ((fr - mean) / std[:, None, None]).reshape(len(fr), -1).astype(np.float64)  # noqa: E731
    _, _, vt = np.linalg.svd(np.concatenate([z(ep.frames[:k]) for ep, k in zip(eps, cut)]), full_matrices=False)
    phi = vt[:r]
    seqs = [((phi @ z(ep.frames[:k]).T).T, ep.u[:k].astype(np.float64)) for ep, k in zip(eps, cut)]
    test = load_episodes([f"{root}/campaign_test/test_steps_s11.h5", f"{root}/campaign_test/test_feedback_s21.h5"])
    return z, phi, seqs, test


def fit(seqs, d, kind, ridge):
    """The one-step ridge fit a_{t+1} = M features(t) over every training sequence."""
    x = [features(a, u, t, d, kind) for a, u in seqs for t in range(d, len(a) - 1)]
    y = [a[t + 1] for a, u in seqs for t in range(d, len(a) - 1)]
    x, y = np.array(x), np.array(y)
    return np.linalg.solve(x.T @ x + ridge * np.eye(x.shape[1]), x.T @ y).T


def rollouts(test, z, phi, horizon, step):
    """Per held-out start (every 8th, after 16 frames): (zt, at, s0, a) with a rolled out by ``step(a, u, t)``."""
    for ep in test:
        zt, u = z(ep.frames), ep.u.astype(np.float64)
        at = (phi @ zt.T).T
        for s0 in range(16, len(zt) - horizon - 1, 8):
            a = at.copy()
            with np.errstate(all="ignore"):
                for t in range(s0, s0 + horizon):
                    a[t + 1] = step(a, u, t)
            yield zt, at, s0, a


def score(m, d, kind, test, z, phi, horizon):
    """Mean fluctuation error (%) of the decoded prediction over steps 1..horizon, and the number of starts."""
    errs = []
    for zt, _, s0, a in rollouts(test, z, phi, horizon, lambda a, u, t: m @ features(a, u, t, d, kind)):
        pred, truth = a[s0 + 1:s0 + 1 + horizon] @ phi, zt[s0 + 1:s0 + 1 + horizon]
        errs.append(np.abs(pred - truth).sum() / np.abs(truth).sum())
    return 100 * float(np.mean(errs)), len(errs)


def mean_field_report(seqs, test, z, phi, r, horizon) -> None:
    """Where the linear delay model's error sits (per mode group), and its amplitude of modes 1-2."""
    m, groups, err, total, ratio = fit(seqs, 4, "linear", 1.0), [(0, 2), (2, 4), (4, 8), (8, 16), (16, r)], 0, 0, []
    for zt, at, s0, a in rollouts(test, z, phi, horizon, lambda a, u, t: m @ features(a, u, t, 4, "linear")):
        p, q = a[s0 + horizon // 2 + 1:s0 + horizon + 1], at[s0 + horizon // 2 + 1:s0 + horizon + 1]
        err = err + np.array([((p[:, i:j] - q[:, i:j]) ** 2).sum() for i, j in groups])
        total += (zt[s0 + horizon // 2 + 1:s0 + horizon + 1] ** 2).sum()
        ratio.append(np.linalg.norm(p[-16:, :2], axis=1).mean() / np.linalg.norm(q[-16:, :2], axis=1).mean())
    print(f"linear d = 4, steps {horizon // 2 + 1}..{horizon}: squared error per mode group / squared field: "
          + ", ".join(f"modes {i + 1}-{j}: {100 * e / total:.1f} %" for (i, j), e in zip(groups, err)))
    print("predicted / true amplitude of modes 1-2 over the last 16 steps, 10 / 50 / 90 % of the starts: "
          + " / ".join(f"{v:.2f}" for v in np.percentile(ratio, [10, 50, 90])))


MEAN_FIELD = [("linear", 4, 1.0), ("input3", 4, 1.0), ("cubic4", 4, 1.0), ("landau2", 4, 1.0), ("landau4", 4, 1.0),
              ("landau6", 4, 1.0), ("landau8", 4, 1.0), ("landau16", 4, 1.0), ("landau6", 2, 1.0), ("landau6", 8, 1.0)]
VARIANTS = [("linear", 0, 1.0), ("linear", 1, 1.0), ("linear", 2, 1.0), ("linear", 4, 1.0), ("linear", 8, 1.0),
            ("bilinear", 0, 1.0), ("bilinear", 2, 1.0), ("bilinear", 4, 10.0), ("quad4", 0, 1.0), ("quad4", 2, 100.0),
            ("quad8", 2, 100.0)]  # (kind, delays d, ridge)


def main(root: str, r: int = 32, horizon: int = 64, mean_field: bool = False) -> None:
    z, phi, seqs, test = basis(root, r)
    if mean_field:  # where the linear delay model's error sits, then the mean-field terms (docs/learning.md)
        mean_field_report(seqs, test, z, phi, r, horizon)
    print(f"| model | ridge | fluct. error 1..{horizon} | starts |\n|---|---|---|---|")
    for kind, d, ridge in MEAN_FIELD if mean_field else VARIANTS:
        e, n = score(fit(seqs, d, kind, ridge), d, kind, test, z, phi, horizon)
        print(f"| {kind}, d = {d} | {ridge:g} | {e:.1f} % | {n} |", flush=True)


if __name__ == "__main__":
    flag = "--mean-field" in sys.argv
    args = [a for a in sys.argv[1:] if a != "--mean-field"]
    main(args[0], *(int(v) for v in args[1:3]), mean_field=flag)
