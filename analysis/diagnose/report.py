"""The diagnosis report: an HTML page with PNG plots (matplotlib, Agg) and the extended model's config."""

from __future__ import annotations

import html
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import analysis.diagnose.compare as compare  # noqa: E402
from analysis.diagnose.run import Diagnosis  # noqa: E402


def write_report(diag: Diagnosis, out_dir: str | Path, title: str = "quakeloop diagnose") -> Path:
    """Write index.html + PNGs + diagnosis.json into out_dir; returns the HTML path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pngs = [_time_histories(diag, out / "time_histories.png"), _spectra(diag, out / "spectra.png"),
            _transfer(diag, out / "transfer.png"), _residuals(diag, out / "residuals.png")]
    (out / "diagnosis.json").write_text(json.dumps(diag.to_json(), indent=2))
    rows = "".join(f"<tr><td>{i + 1}</td><td>{html.escape(r['cause'])}</td><td>{html.escape(str(r['location']))}"
                   f"</td><td>{r['score']:.4g}</td></tr>" for i, r in enumerate(diag.ranked))
    ch = diag.comparison["channels"]
    chrows = "".join(f"<tr><td>{c}</td><td>{v['nrmse_fit_nominal']:.4g}</td><td>{v['nrmse_heldout_nominal']:.4g}</td>"
                     f"<td>{v['nrmse_heldout_extended']:.4g}</td><td>{v['noise_sigma']:.3g}</td></tr>"
                     for c, v in ch.items())
    g = diag.gain
    body = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto}} td,th{{padding:2px 8px;border-bottom:1px solid #ddd}}
img{{max-width:100%}}</style></head><body>
<h1>{html.escape(title)}</h1>
<p><b>Cause:</b> {html.escape(diag.cause)} &nbsp; <b>location:</b> {html.escape(str(diag.location))}
&nbsp; <b>frequency:</b> {diag.frequency_hz}</p>
<p><b>Parameters:</b> {html.escape(json.dumps(diag.parameters))}</p>
<p><b>Gain</b> (held-out NRMSE, mean over channels): {g['before']:.4g} &rarr; {g['after']:.4g}
(improvement {100 * g['improvement']:.1f} %)</p>
<p><b>Evidence:</b> {html.escape(diag.evidence)}</p>
<p><b>Extended model:</b> {html.escape('; '.join(diag.effects) or 'none')}</p>
<p>Fit part {diag.comparison['split']['fit_s']} s, held-out part {diag.comparison['split']['heldout_s']} s;
{html.escape(diag.comparison['mode'])}.</p>
<h2>Ranking (held-out whitened residual J, 1 = noise only)</h2>
<table><tr><th>#</th><th>cause</th><th>location</th><th>score</th></tr>{rows}</table>
<h2>Channels (NRMSE)</h2>
<table><tr><th>channel</th><th>fit, nominal</th><th>held-out, nominal</th><th>held-out, extended</th>
<th>noise sigma</th></tr>{chrows}</table>
<p>Modes (Hz, zeta) from the ground &rarr; top-floor transfer function: measured
{diag.comparison['modes_measured']}, nominal simulation {diag.comparison['modes_nominal_sim']}; frame modes of the
nominal model {diag.comparison.get('modes_nominal_model')}, identified from the data (all story stiffnesses
and zeta fitted: {diag.comparison.get('frame_identification')}) {diag.comparison.get('modes_identified')}, of the
extended model
{diag.comparison.get('modes_extended_model')}. {html.escape(diag.comparison['modes_note'])}.</p>
<p>Warnings: {html.escape('; '.join(diag.warnings) or 'none')}</p>
{''.join(f'<h2>{p.stem.replace("_", " ")}</h2><img src="{p.name}">' for p in pngs)}
</body></html>"""
    path = out / "index.html"
    path.write_text(body)
    return path


def _held(diag: Diagnosis) -> tuple[slice, np.ndarray]:
    n = len(diag.ctx.ground)
    t = np.arange(n) * diag.ctx.dt_s
    return slice(diag.n_fit, n), t


def _time_histories(diag: Diagnosis, path: Path) -> Path:
    ev, ext = diag.evaluator, diag.extended_pred
    chans = [c for c in diag.ctx.channels if c.startswith(("accel", "damper"))]
    sl, t = _held(diag)
    w = slice(sl.start, min(sl.stop, sl.start + int(4.0 / diag.ctx.dt_s)))
    fig, axes = plt.subplots(len(chans), 1, figsize=(10, 2.2 * len(chans)), sharex=True, squeeze=False)
    for ax, c in zip(axes[:, 0], chans, strict=True):
        ax.plot(t[w], ev.meas[c][w], "k", lw=0.8, label="measured")
        ax.plot(t[w], ev.base_full[c][w], "C0", lw=0.8, label="nominal")
        ax.plot(t[w], ext[c][w], "C3--", lw=0.8, label="extended")
        ax.set_ylabel(c, fontsize=8)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time (s), held-out part")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _spectra(diag: Diagnosis, path: Path) -> Path:
    ev, ext = diag.evaluator, diag.extended_pred
    fs = 1.0 / diag.ctx.dt_s
    chans = [c for c in diag.ctx.channels if c.startswith("accel")]
    fig, axes = plt.subplots(1, len(chans), figsize=(4 * len(chans), 3.2), squeeze=False)
    for ax, c in zip(axes[0], chans, strict=True):
        for x, style, lab in ((ev.meas[c], "k", "measured"), (ev.base_full[c], "C0", "nominal"),
                              (ext[c], "C3--", "extended"), (ev.meas[c] - ev.base_full[c], "C2:", "residual")):
            f, p = compare.welch(x, fs)
            ax.semilogy(f, p, style, lw=0.8, label=lab)
        ax.set_xlim(0, min(40, fs / 2))
        ax.set_title(c, fontsize=9)
        ax.set_xlabel("Hz")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _transfer(diag: Diagnosis, path: Path) -> Path:
    ev, ext, ctx = diag.evaluator, diag.extended_pred, diag.ctx
    fs = 1.0 / ctx.dt_s
    top = f"accel_{ctx.data.n_floors}_mps2"
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for y, style, lab in ((ev.meas[top], "k", "measured"), (ev.base_full[top], "C0", "nominal"),
                          (ext[top], "C3--", "extended")):
        f, H, coh = compare.transfer(ctx.ground, y, fs)
        a1.semilogy(f, np.abs(H), style, lw=0.8, label=lab)
        if lab == "measured":
            a2.plot(f, coh, "k", lw=0.8)
    a1.set_ylabel(f"|H| ground -> {top}")
    a1.legend(fontsize=8)
    a2.set_ylabel("coherence (measured)")
    a2.set_xlabel("Hz")
    a2.set_xlim(0, min(30, fs / 2))
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _residuals(diag: Diagnosis, path: Path) -> Path:
    ev, ctx = diag.evaluator, diag.ctx
    sl, _ = _held(diag)
    worst = max(ctx.channels, key=lambda c: diag.comparison["channels"][c]["nrmse_heldout_nominal"])
    inputs = {"ground_accel_mps2": ctx.ground[sl]}
    for j, d in enumerate(ctx.system.damper_names):
        if ctx.has_cmd:
            inputs[f"damper_{d}_cmd_V"] = ctx.cmd_sent[sl, j]
    fs = 1.0 / ctx.dt_s
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.4))
    for label, pred, style in (("nominal", ev.base_full, "C0"), ("extended", diag.extended_pred, "C3")):
        rt = compare.residual_test(worst, ev.meas[worst][sl] - pred[worst][sl], inputs, fs)
        L = len(rt.lags) // 2
        axes[0].plot(rt.lags[L:], rt.auto[L:], style, lw=0.9, label=label)
        for k, c in rt.cross.items():
            axes[1].plot(rt.lags, c, style, lw=0.8, alpha=1.0 if k.startswith("ground") else 0.5,
                         label=f"{label}: {k}")
    for ax in axes:
        ax.axhline(rt.bound, color="grey", ls="--", lw=0.8)
        ax.axhline(-rt.bound, color="grey", ls="--", lw=0.8)
        ax.set_xlabel("lag (s)")
        ax.legend(fontsize=7)
    axes[0].set_title(f"residual autocorrelation, {worst} (99 % bounds)", fontsize=9)
    axes[1].set_title("cross-correlation residual vs inputs", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
