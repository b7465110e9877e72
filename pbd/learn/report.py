"""The regression report, in the spirit of the paper's Table 1: per primitive C-surface its
contact, estimated (b, c, d, e, f), truth where known, errors, RMSE, data count, the
formations that contributed and whether the data identify it; with the holder model, its
placement against the CAD and that placement's uncertainty (one sigma), and the paper's
independent per-surface fit beside each surface as the baseline."""

from __future__ import annotations

import numpy as np

from pbd.learn.pipeline import LearnResult


def _rows(res: LearnResult) -> list[dict]:
    ev = res.evaluation.get("surfaces", {})
    rows = []
    for i, (label, f) in enumerate(res.fits.items(), 1):
        p = f.params
        e = ev.get(label)
        rows.append({
            "id": f"c{i}", "contact": label, "type": f"{f.contact.type} {f.contact.part}",
            "est": p, "truth": e["truth"] if e else None,
            "dv": e["vertex_error"] * 1e3 if e else None, "dn": np.rad2deg(e["normal_error"]) if e else None,
            "db": e["offset_error"] * 1e3 if e else None,
            "dv_ind": e["independent"]["vertex_error"] * 1e3 if e else None,
            "rmse": f.rmse * 1e3, "n": f.n_points, "out": f.n_outliers, "demos": len(f.demos),
            "states": len(f.states), "ok": f.identified, "reason": f.reason, "pos": f.position_se * 1e3,
        })
    return rows


def within_tolerance(e: dict, vertex: float = 2e-3, normal: float = np.deg2rad(1.0), offset: float = 2e-3) -> bool:
    """Whether a surface's errors (vertex [m], normal [rad], offset [m]) are within the bounds."""
    return e["vertex_error"] <= vertex and e["normal_error"] <= normal and e["offset_error"] <= offset


def _f(x, fmt):
    return "-" if x is None or not np.isfinite(x) else format(x, fmt)


def placement_line(res: LearnResult) -> str | None:
    """The holder's placement against its CAD with one-sigma uncertainties (and its error,
    where the truth is known)."""
    if res.holder is None:
        return None
    g, sd = res.holder.placement, res.holder.placement_sd
    line = (f"holder placed against its CAD by ({1e3 * g[0]:+.2f} +- {1e3 * sd[0]:.2f}, {1e3 * g[1]:+.2f} +- "
            f"{1e3 * sd[1]:.2f}) mm and {np.rad2deg(g[2]):+.3f} +- {np.rad2deg(sd[2]):.3f} deg (1 SD, about "
            f"({res.holder.model.c0[0]:.3f}, {res.holder.model.c0[1]:.3f}) m); residual scale "
            f"{1e3 * res.holder.sigma:.2f} mm, {int(np.count_nonzero(~res.holder.inliers))} of "
            f"{len(res.holder.inliers)} samples dropped as belonging to no surface")
    if res.holder.drift is not None:
        dr = res.holder.drift
        line += (f"; tracker drift fitted with it, a random walk of {1e3 * dr.prior.walk:.2f} mm/sqrt(s): "
                 f"{1e3 * dr.rms:.2f} mm rms over the contacts, largest {1e3 * dr.largest:.2f} mm")
    pl = res.evaluation.get("placement")
    if pl:
        e = pl["error"]
        line += f"; error against the truth ({1e3 * e[0]:+.2f}, {1e3 * e[1]:+.2f}) mm, {np.rad2deg(e[2]):+.3f} deg"
    return line


def summary_lines(res: LearnResult) -> list[str]:
    out = [line] if (line := placement_line(res)) else []
    seg = res.evaluation.get("segmentation")
    if seg:
        out.append(f"segmentation ({seg['mode']}): {seg['boundaries']} boundaries, "
                   f"{100 * seg['within_2_samples']:.1f} % within 2 samples of truth, "
                   f"median error {seg['median_error_samples']:.0f} samples; per-sample accuracy "
                   f"{100 * seg['sample_accuracy']:.1f} % (operator labels as given: "
                   f"{100 * seg['operator_sample_accuracy']:.1f} %)")
    ev = res.evaluation.get("surfaces")
    if ev:
        jv = np.array([e["vertex_error"] for e in ev.values()]) * 1e3
        iv = np.array([e["independent"]["vertex_error"] for e in ev.values()]) * 1e3
        bad = [k for k in ev if not res.independent[k].identified]
        out.append(f"vertex error median: {res.method} {np.median(jv):.2f} mm, independent {np.median(iv):.2f} mm "
                   f"({len(ev)} surfaces); on the {len(bad)} the independent fits leave unidentified: {res.method} "
                   f"{np.median([ev[k]['vertex_error'] for k in bad]) * 1e3 if bad else float('nan'):.2f} mm, "
                   f"independent {np.median([ev[k]['independent']['vertex_error'] for k in bad]) * 1e3 if bad else float('nan'):.2f} mm")
        confident = [k for k, f in res.fits.items() if f.identified]
        worst = max((ev[k]["vertex_error"] for k in confident), default=float("nan")) * 1e3
        out.append(f"identified surfaces: {len(confident)} of {len(res.fits)}; largest vertex error among them "
                   f"{worst:.2f} mm")
        within = [k for k, e in ev.items() if res.fits[k].n_points and within_tolerance(e)]
        touched = [k for k in ev if res.fits[k].n_points]
        out.append(f"surfaces within 2 mm / 1 deg / 2 mm of the truth: {len(within)} of the {len(touched)} with data "
                   f"({res.method}); independent fits: "
                   f"{sum(within_tolerance(ev[k]['independent']) for k in touched)}")
    return out


def terminal_table(res: LearnResult) -> str:
    head = (f"{'id':>4} {'contact':22s} {'type':8s} {'b':>8s} {'c':>8s} {'d':>8s} {'e':>7s} {'f':>7s} "
            f"{'dv[mm]':>7s} {'dn[deg]':>7s} {'db[mm]':>7s} {'rmse':>6s} {'N':>5s} {'demos':>5s} {'id?':>4s}")
    lines = [head, "-" * len(head)]
    for r in _rows(res):
        p = r["est"]
        lines.append(f"{r['id']:>4} {r['contact']:22s} {r['type']:8s} {p['b']:8.4f} {p['c']:8.4f} {p['d']:8.4f} "
                     f"{p['e']:7.4f} {p['f']:7.4f} {_f(r['dv'], '7.2f')} {_f(r['dn'], '7.2f')} {_f(r['db'], '7.2f')} "
                     f"{_f(r['rmse'], '6.3f')} {r['n']:5d} {r['demos']:5d} {'yes' if r['ok'] else 'no':>4s}")
    return "\n".join(lines + [""] + summary_lines(res))


def markdown(res: LearnResult) -> str:
    out = [f"# C-space model of '{res.task.name}'", "",
           f"Segmentation: {res.segmentation}; fit: {res.method}. Errors against the demonstrations' ground "
           "truth (synthetic data only). `dv`: vertex error, `dn`: normal error, `db`: offset error, "
           "`dv ind.`: vertex error of the independent per-surface fit, `pos. SE`: how well the surface is "
           "known where it was touched.", "",
           "| id | contact | type | b | c | d | e | f | truth (b, c, d, e, f) | dv [mm] | dn [deg] | db [mm] | "
           "dv ind. [mm] | RMSE [mm] | N (outliers) | demos | formations | pos. SE [mm] | identified |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in _rows(res):
        p, t = r["est"], r["truth"]
        truth = "-" if t is None else ", ".join(f"{t[k]:.4f}" for k in "bcdef")
        ident = "yes" if r["ok"] else f"no: {r['reason']}"
        out.append(f"| {r['id']} | `{r['contact']}` | {r['type']} | {p['b']:.4f} | {p['c']:.4f} | {p['d']:.4f} | "
                   f"{p['e']:.4f} | {p['f']:.4f} | {truth} | {_f(r['dv'], '.2f')} | {_f(r['dn'], '.2f')} | "
                   f"{_f(r['db'], '.2f')} | {_f(r['dv_ind'], '.2f')} | {_f(r['rmse'], '.3f')} | {r['n']} ({r['out']}) | "
                   f"{r['demos']} | {r['states']} | {_f(r['pos'], '.2f')} | {ident} |")
    if res.drift is not None:
        out += ["", "## Tracker drift", "",
                f"Estimated from the contacts (`pbd fit --drift`: knots every {res.drift.knot_spacing:g} s, "
                f"axes {res.drift.axes}) and taken out before fitting; largest offset per demonstration:", ""]
        out += [f"- {name}: {1e3 * float(np.abs(o).max(initial=0.0)):.2f} mm" for name, o in res.offsets.items()]
    out += ["", "## Summary", ""] + [f"- {line}" for line in summary_lines(res)] + [""]
    return "\n".join(out)
