"""The demo's report: the answer (five lines), report.md by section, report.html, and the CLI's rows.

Everything here formats a finished summary (``summary.json`` of ``koop.demo``); nothing runs.
``report_html`` renders report.md with markdown-it-py (CommonMark and tables) and embeds its
PNG figures as data URIs, so the HTML file opens offline; the animations stay beside it.
"""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

from markdown_it import MarkdownIt

from learn.evaluate import ci_text, clip_text
from mpc.config import CRITERION, verdict
from mpc.spread import spread_verdict
from taichi_cfd import validate as v
from taichi_cfd.signals import williamson_st

# the paper's numbers (Morton et al. 2018, sections 5-6) and the literature's
PAPER = {"cd_mean": "1.40-1.45 (unconfined, approx.)",  # at Re 50; the St reference is Williamson's fit at the Re run
         "unforced_128": "mean relative error < 0.2 % over 128 steps (Koopman)",
         "forced_64": "errors stay bounded over 64 steps",
         "mpc": "shedding suppressed, residuals fall monotonically (~750 steps)",
         "analysis": "d* ~ 1.64 D behind the rear surface, K = 0.4",
         "pcontrol": "0.4 v(d*) suppresses; d*/2 and 2 d* do not"}


GOAL_TEXT = {"re45": "the Re 45 steady state (the paper's)",
             "base": "the unstable base flow at the run's Re (selective frequency damping)"}

def _num(x, fmt=".3f") -> str:
    return "-" if x is None else format(x, fmt)


LABELS = {"koopman": "Deep Koopman", "dmd": "DMD", "hdmd": "DMD, time delays",
          "hdmd_mf": "DMD, time delays, mean-field terms", "takeishi": "Takeishi", "vbf": "Deep VBF",
          "mean_field": "mean field", "persistence": "persistence"}


def _error_ci(e: dict) -> str:
    """'36.6 % [33.0, 40.1]': the fluctuation error, mean over steps 1..h, and its 90 % interval."""
    return ci_text(e, unit=" %", count=False)




NO_BASELINES = ("trained to Deep Koopman's count of optimizer updates, each takes about as long as Deep Koopman's "
                "own training; koop demo --baselines runs them")


def _prediction_line(s: dict, name: str, label: str) -> str:
    """One answer line: every model and the trivial predictors at the longest horizon of ``name``."""
    h = str(max(s["evaluation"][name]["horizons"]))
    rows = {k.removesuffix(f"_{name}"): v[h] for k, v in s["prediction"].items() if k.endswith(f"_{name}")}
    n = min(e.get("independent", 0) for e in rows.values())
    models = ", ".join(f"{LABELS.get(k, k)} {_error_ci(e)}" for k, e in rows.items() if k not in ("mean_field", "persistence"))
    trivial = ", ".join(f"{LABELS[k]} {_error_ci(rows[k])}" for k in ("mean_field", "persistence") if k in rows)
    left = "" if s.get("baselines", True) else f"; Takeishi and Deep VBF not run ({NO_BASELINES})"
    return (f"**Prediction, {label}, {h} steps** (fluctuation error, mean over steps 1..{h}, 90 % interval over "
            f"{n} independent windows): {models}; against {trivial}{left}.")


def _cost(wall: dict) -> str:
    """'31.2 min', or, when stages were reused, '31.2 min of stages (4.0 in this run)'."""
    full, now = wall.get("all_stages", wall["total"]), wall["total"]
    return f"{now / 60:.1f} min" if full <= 1.05 * now else \
        f"{full / 60:.1f} min of stages ({now / 60:.1f} in this run, the rest reused from an earlier run)"


def answer(s: dict) -> list[str]:
    """The five lines a researcher reads first: control, the P-laws, prediction twice, the cost."""
    m, a, law = s["mpc"], s["analysis"], s["pcontrol_mpc_law"]
    p = s["pcontrol"]
    lag = f", a sensor {a['lag']} intervals late" if a.get("lag") else ""
    cut = [k for k, b in s["budget"].items() if b["budget_cut"]]
    sp, n = s["spreads"], s["starts"]

    def worst(name: str, key: str = "lift_ratio") -> str:
        v = sp[name][key]
        return f"{v['max']:.3f} (median {v['median']:.3f})" if n > 1 else f"{v['max']:.3f}"
    return [
        f"**Does MPC suppress shedding?** With Deep Koopman: {spread_verdict(sp['mpc'])} (worst lift "
        f"ratio over {n} start phases {worst('mpc')}, residual ratio {worst('mpc', 'residual_ratio')}, mean u "
        f"{m['u_mean']:+.4f} from the first); with DMD: {spread_verdict(sp['mpc_dmd'])} "
        f"({worst('mpc_dmd')} / {worst('mpc_dmd', 'residual_ratio')}) - last 100 of {s['control_steps']} intervals "
        f"against the uncontrolled run from the same phase; {CRITERION}.",
        f"**The P-law:** 0.4 v(d*)/U: {spread_verdict(sp['pcontrol_d*'])} (worst lift ratio "
        f"{worst('pcontrol_d*')}, residual ratio {worst('pcontrol_d*', 'residual_ratio')}; at "
        f"d*/2 {p['d*/2']['lift_ratio']:.2f}, at 2 d* {p['2d*']['lift_ratio']:.2f}); the law read off the MPC run, "
        f"u = {law['gain']:.3f} v at ({law['probe_xy'][0]:.2f}, {law['probe_xy'][1]:.2f}) D{lag}, "
        f"{verdict(law['lift_ratio'], law['residual_ratio'])} in closed loop (lift ratio {law['lift_ratio']:.3f}, residual "
        f"ratio {law['residual_ratio']:.3f}, mean u "
        f"{law['u_mean']:+.4f}, mean C_L {law['cl_mean']:+.4f}).",
        _prediction_line(s, "unforced", "unforced continuation"),
        _prediction_line(s, "forced", "held-out steps and feedback episodes"),
        f"**Cost:** {_cost(s['wall_s'])} on {s['machine']}; "
        + (f"**budget cut** by train.max_minutes in {', '.join(cut)}: those numbers depend on the machine's speed."
           if cut else "no budget was cut (every model trained its full count of epochs or stopped on its plateau)."),
    ]


def report(s: dict, evaluated: dict) -> str:
    """A Markdown report: the answer first, then the MPC figure, then the details by part."""
    parts = (_header(s), _solver_section(s), _prediction_section(s, evaluated), _control_section(s),
             _analysis_section(s), _figures_section(evaluated), _budget_sections(s))
    return "\n".join(line for part in parts for line in part) + "\n"


def _header(s: dict) -> list[str]:
    """The title, the run's flow and grid, a budget-cut warning, the five answer lines and the MPC's lift."""
    sol, c = s["solver"], s["config"]
    fl, ob = c["flow"], c["observation"]
    lines = ["# koop demo report", "",
             f"Re {sol['re']:g}, {fl['cells_per_d']} cells per D, domain x in [{fl['x_min']:g}, {fl['x_max']:g}] D, "
             f"|y| <= {fl['y_half']:g} D; observation {ob['ny']} x {ob['nx']} ({', '.join(ob['channels'])}); "
             f"control runs of {s['control_steps']} intervals of {c['sim']['snapshot_interval']:g} D/U from the "
             "developed shedding state.", ""]
    if s["budget_cut"]:
        lines += ["**A time cap cut a training budget: these numbers depend on the machine (see Training).**", ""]
    lines += ["## The answer", ""] + [f"{k + 1}. {t}" for k, t in enumerate(s["answer"])]
    return lines + ["", "![MPC with Deep Koopman: lift](mpc/mpc_lift.png)", ""]


def _solver_section(s: dict) -> list[str]:
    sol, val = s["solver"], s["validation"]
    cd_ref = PAPER["cd_mean"] if sol["re"] == 50 else "n/a (the range is for Re 50)"
    return ["## Solver", "", "| quantity | reference | koop |", "|---|---|---|",
            f"| DFG 2D-1 C_D, C_L ({val['cells_per_d']} cells per D) | 5.57-5.59, 0.0104-0.0110 (Schafer & Turek) | "
            f"{val['cd']:.4f}, {val['cl']:.5f} |",
            f"| Re {sol['re']:g} St (raw / blockage-corrected) | {williamson_st(sol['re']):.3f} (Williamson 1996 fit) "
            f"| {sol['st']:.4f} / {sol['st_corrected']:.4f} |",
            f"| Re {sol['re']:g} mean C_D | {cd_ref} | {sol['cd_mean']:.3f} |",
            f"| solver MLUPS while recording | | {sol['mlups']:.1f} |", ""]


def _prediction_section(s: dict, evaluated: dict) -> list[str]:
    """Every model at every horizon on both test sets (and per signal kind), then the MPC's view."""
    horizons = s["evaluation"]["unforced"]["horizons"]
    width = len(horizons)
    lines = ["## Prediction", "",
             "Fluctuation-normalised error L1(x^ - x) / L1(x - x_mean), mean over steps 1..h, with its 90 % "
             "block-bootstrap interval and the number n of independent (frame-disjoint) windows; the paper's "
             "relative error L1(x^ - x) / L1(x) in brackets (the mean field scores ~0.2 % on it). Eigenvalue clip "
             "at prediction: " + "; ".join(f"{k}: {clip_text(r.get('max_radius', {}))}" for k, r in evaluated.items())
             + ".", "", "| test data | model | paper | " + " | ".join(f"h = {h}" for h in horizons) + " |",
             "|---|---|---|" + "---|" * width]
    for name, label in (("unforced", "unforced continuation"), ("forced", "held-out steps + feedback")):
        for model, hs in evaluated[name]["models"].items():
            cells = [f"{_error_ci(e)} (n {e.get('independent', '-')}) ({100 * e['rel_err_mean']:.3f} %)" for e in hs.values()]
            paper = {("unforced", "koopman"): PAPER["unforced_128"], ("forced", "koopman"): PAPER["forced_64"]}
            cells += [""] * (width - len(cells))
            lines.append(f"| {label} | {LABELS.get(model, model)} | {paper.get((name, model), '')} | "
                         + " | ".join(cells) + " |")
        by_kind = evaluated[name].get("by_kind", {})
        for kind, r in (by_kind.items() if len(by_kind) > 1 else ()):
            for model, hs in r["summary"].items():
                cells = [f"{_error_ci(e)} (n {e.get('independent', '-')})" for e in hs.values()] + [""] * (width - len(hs))
                lines.append(f"| {kind} episodes only | {LABELS.get(model, model)} | | " + " | ".join(cells) + " |")
    proto = evaluated["forced"].get("control_protocol")
    if proto:
        lines += ["", f"The MPC's view (A from {proto['history']} steps, then {proto['horizon']} steps from the newest "
                  "frame under the recorded inputs, held-out data): probe v / lift proxy error over the rms of the truth: "
                  + "; ".join(f"{LABELS.get(k, k)} {_num(e['probe_err_mean'])} / {_num(e['lift_err_mean'])}"
                              for k, e in evaluated["forced"].get("control", {}).items()) + "."]
    return lines


def _control_section(s: dict) -> list[str]:
    """Every controller from the demo's start, then the spreads over the start phases."""
    lines = ["", "## Control", "",
             f"Ratios against the uncontrolled run from the same start over the last 100 of {s['control_steps']} "
             f"intervals: amplitude of C_L (lift) and mean |momentum residual|; {CRITERION} (a run that "
             "cancels the lift while the residual stays large: lift cancelled, wake still sheds). The MPC's goal: "
             f"{GOAL_TEXT[s['goal'].get('goal_kind', 're45')]}. Mean u, mean |u| and mean C_L over the same "
             "intervals: a controller that calms the wake by holding a steady rotation shows there.", "",
             "| controller | paper | lift ratio | residual ratio | max abs u | mean u | mean abs u | mean C_L | mean C_D "
             "(uncontrolled) | drag share | mean u^2 | at the bound |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    law = s["pcontrol_mpc_law"]
    rows = [(f"MPC, Deep Koopman (r = {s['mpc']['r']:g}, {s['mpc'].get('scale', 'step')} scale)", PAPER["mpc"], s["mpc"]),
            (f"MPC, DMD (r = {s['mpc_dmd']['r']:g}, {s['mpc_dmd'].get('scale', 'step')} scale)", "", s["mpc_dmd"])]
    rows += [(f"P-law 0.4 v/U at {p}", PAPER["pcontrol"] if p == "d*" else "", m) for p, m in s["pcontrol"].items()]
    rows.append((f"the law read off MPC: {law['gain']:.3f} v at ({law['probe_xy'][0]:.2f}, {law['probe_xy'][1]:.2f}) D",
                 PAPER["analysis"], law))
    for label, paper, m in rows:
        lines.append(f"| {label} | {paper} | {_num(m['lift_ratio'])} | {_num(m['residual_ratio'])} | {_num(m['max_abs_u'])} | "
                     f"{_num(m.get('u_mean'), '+.4f')} | {_num(m.get('abs_u_mean'), '.4f')} | {_num(m.get('cl_mean'), '+.4f')} | "
                     f"{_num(m.get('cd_mean'), '.4f')} ({_num(m.get('cd_mean_reference'), '.4f')}) | "
                     f"{_num(m.get('drag_share'), '.0%')} | {_num(m.get('u2_mean'), '.4f')} | "
                     f"{_num(m.get('bound_fraction'), '.0%')} |")
    if s["starts"] <= 1:
        return lines
    lines += ["", f"From {s['starts']} phases of the shedding cycle (leads "
              f"{', '.join(f'{x:.2f}' for x in s['leads'])} D/U after the start, over half the period "
              f"{s['period']:.2f} D/U: the other half is their mirror image), each against its own uncontrolled "
              "reference: median [min, max].", "",
              "| controller | lift ratio | residual ratio | mean u | mean C_L |", "|---|---|---|---|---|"]
    for name, label in (("mpc", "MPC, Deep Koopman"), ("mpc_dmd", "MPC, DMD"), ("pcontrol_d*", "P-law 0.4 v/U at d*")):
        sp = s["spreads"][name]
        lines.append(f"| {label} | " + " | ".join(
            f"{sp[k]['median']:{f}} [{sp[k]['min']:{f}}, {sp[k]['max']:{f}}]"
            for k, f in (("lift_ratio", ".3f"), ("residual_ratio", ".3f"), ("u_mean", "+.4f"), ("cl_mean", "+.4f")))
            + " |")
    return lines


def _analysis_section(s: dict) -> list[str]:
    """``koop mpc analyze --law`` on the MPC run: the P-law its inputs follow, its exact law, its cost."""
    a = s["analysis"]
    lw, sp = a["law"], a["spectrum"]
    return ["", f"`koop mpc analyze --law` on the MPC run (the {a['region']}): the law u = K v(x, t - lag) / U with "
            f"the best fit at the smallest lag is at {a['d_star_behind_rear']:.2f} D behind the rear surface "
            f"(x = {a['x_over_d']:.2f}, y = {a['y_over_d']:.2f} D), K = {a['gain']:.3f}, lag {a['lag']}, R^2 "
            f"{a['score']:.3f} (correlation {a['correlation']:.3f}; at the shedding frequency |U/V| "
            f"{sp['amplitude_ratio']:.3f}, phase {sp['phase_deg']:.0f} deg); {a['near_ties']} near-ties (one every "
            f"half wavelength and lag: a travelling wave), listed in mpc/analysis.json. At d* the lag-0 law has K "
            f"{a['at_d_star']['gain']:.3f}, R^2 {a['at_d_star']['score']:.2f}. The MPC's exact law u_0 = k'c + k_0 "
            f"reproduces its inputs to {lw['max_abs_deviation']:.1e}; its sensitivity to v peaks at "
            f"({lw['peak_x_over_d']:.2f}, {lw['peak_y_over_d']:.2f}) D (mpc/mpc_law.png). Controller / solver ms per "
            f"interval: Deep Koopman {_num(s['mpc']['controller_ms_per_step'], '.2f')} / "
            f"{_num(s['mpc']['solver_ms_per_interval'], '.1f')}, DMD {_num(s['mpc_dmd']['controller_ms_per_step'], '.2f')} / "
            f"{_num(s['mpc_dmd']['solver_ms_per_interval'], '.1f')}.", ""]


def _figures_section(evaluated: dict) -> list[str]:
    lines = ["## Figures", "", "![DFG 2D-1](dfg1.png)", "", "![unforced vorticity](unforced_vorticity.gif)", ""]
    for name in ("unforced", "forced"):
        lines += [f"![error](eval_{name}/{Path(f).name})" for f in evaluated[name]["files"]["figures"]]
        lines += ["", f"![prediction](eval_{name}/prediction.gif)", "", f"![loss](model_{name}/loss.png)", ""]
    for name in ("mpc", "mpc_dmd"):
        lines += [f"![{name}]({name}/mpc_residual.png)", ""]
    return lines + ["![MPC with DMD: lift](mpc_dmd/mpc_lift.png)", "", "![MPC snapshots](mpc/mpc_snapshots.png)", "",
                    "![MPC inputs vs K v(d*)](mpc/mpc_inputs.png)", "", "![the MPC's exact law](mpc/mpc_law.png)", "",
                    "![P-law residuals](pcontrol_residuals.png)", ""]


def _budget_sections(s: dict) -> list[str]:
    """What the quick demo gives up against the full runs, the training budgets, the wall times."""
    ep, t = s["epochs"], s["training"]
    base = (f"Takeishi and the VBF each trained as many optimizer updates as Deep Koopman on the same data "
            f"({t['unforced']['updates']} unforced, {t['forced']['updates']} forced)" if s["baselines"] else
            f"Takeishi and the VBF not run ({NO_BASELINES})")
    lines = ["## What the quick demo gives up", "",
             f"Against the full runs (docs/control.md): control episodes of {s['control_steps']} intervals instead of "
             f"750, a control campaign of {s['campaign_scale']:g} x the config's snapshots, the forced Deep Koopman "
             f"model trained {ep['forced_koopman']} epochs, the unforced one {ep['unforced_koopman']}; {base}. The "
             "forced models also train on the P-law episode at d* (stage pcontrol_d*): the suppressed wake MPC drives "
             "the flow into is then in the data.", ""]
    lines += ["## Training", "", "| model | epochs | optimizer updates | stopped by | budget cut | s |",
              "|---|---|---|---|---|---|"]
    lines += [f"| {k} | {r['epochs']} | {r['updates'] or 'closed form'} | {r['stopped_by']} | "
              f"{'yes' if r['budget_cut'] else 'no'} | {r['wall_s']:.0f} |" for k, r in t.items()]
    lines += ["", "## Wall time", "", "| stage | s |", "|---|---|"]
    return lines + [f"| {k} | {w:.0f} |" for k, w in s["wall_s"].items()]


STYLE = ("body{font-family:sans-serif;max-width:60em;margin:2em auto}table{border-collapse:collapse}"
         "td,th{border:1px solid #ccc;padding:2px 6px;font-size:90%}img{max-width:100%}")
IMG = re.compile(r'<img src="([^"]*)" alt="([^"]*)"\s*/?>')


def report_html(markdown: str, folder: Path, title: str = "koop demo report") -> str:
    """report.md as one offline HTML file: rendered by markdown-it-py (CommonMark + tables), each
    PNG it names embedded as a data URI, the animations (a few MB each) referenced beside it, an
    image whose file is missing dropped."""
    body = MarkdownIt("commonmark").enable("table").render(markdown)
    body = IMG.sub(lambda m: _image(folder, html.unescape(m.group(1)), m.group(2)), body)
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style></head><body>\n{body}</body></html>\n")


def _image(folder: Path, src: str, alt: str) -> str:
    """One <img>: a PNG inlined, a GIF linked, nothing when the file is not there."""
    p = folder / src
    if not p.is_file():
        return ""
    if p.suffix == ".gif":
        return f'<img src="{html.escape(src)}" alt="{alt}">'
    return f'<img src="data:image/png;base64,{base64.b64encode(p.read_bytes()).decode()}" alt="{alt}">'

def summary_rows(s: dict) -> list[tuple]:
    """The demo's summary as (quantity, koop, reference band, source) rows for the CLI's table."""
    sol, val, a = s["solver"], s["validation"], s["analysis"]
    rows = [("DFG 2D-1 C_D", val["cd"], v.DFG1_REF["cd"], f"{val['cells_per_d']} cells per D"),
            ("DFG 2D-1 C_L", val["cl"], v.DFG1_REF["cl"], "Schafer & Turek 1996"),
            (f"Re {sol['re']:g} St", sol["st"], None, f"blockage-corrected {sol['st_corrected']:.4f}"),
            (f"Re {sol['re']:g} C_D mean", sol["cd_mean"], None, ""),
            ("solver MLUPS", sol["mlups"], None, "while recording")]
    for name, hs in s["prediction"].items():  # the longest horizon of each test set
        h = str(max(int(k) for k in hs))
        rows.append((f"{name} {h} steps: fluct. error [%] (90 % CI, n)", f"{_error_ci(hs[h])} (n {hs[h].get('independent')})",
                     None, ""))
    for name in ("mpc", "mpc_dmd"):
        m = s[name]
        rows.append((f"{name}: lift / residual ratio, mean u", f"{m['lift_ratio']:.3f} / {m['residual_ratio']:.3f}, "
                     f"{m['u_mean']:+.4f}", None, PAPER["mpc"] if name == "mpc" else ""))
    for name, spread in s["spreads"].items():
        lr = spread["lift_ratio"]
        rows.append((f"{name}: lift ratio over {s['starts']} phases", f"median {lr['median']:.3f}, worst {lr['max']:.3f}",
                     None, ""))
    rows.append(("d* behind rear, K, lag", f"{a['d_star_behind_rear']:.2f} D, {a['gain']:.3f}, {a['lag']}", None,
                 PAPER["analysis"]))
    for p, m in s["pcontrol"].items():
        rows.append((f"P-law at {p}: lift / residual ratio", f"{m['lift_ratio']:.3f} / {m['residual_ratio']:.3f}",
                     None, PAPER["pcontrol"] if p == "d*" else ""))
    law = s["pcontrol_mpc_law"]
    rows.append(("the law read off MPC: lift / residual ratio, mean u",
                 f"{law['lift_ratio']:.3f} / {law['residual_ratio']:.3f}, {law['u_mean']:+.4f}", None, ""))
    rows.append(("budget cut", "yes" if s["budget_cut"] else "no", None, "train.max_minutes is a safety cap"))
    rows += [(f"wall time {k} [s]", w, None, "") for k, w in s["wall_s"].items()]
    return rows


