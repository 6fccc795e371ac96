"""The diagnosis report: one HTML page a reviewer reads top-down, with PNG plots (matplotlib, Agg).

The text is rendered from the diagnosis's JSON result (``Diagnosis.to_json()``), not from its Python objects,
and generically: the verdict and its gain first, then a damper verdict, warnings and how the data were split
when the result has them, the ranking and per-channel tables, and every other field as labelled tables. So
new keys in the result appear on the page without a change here, and no value is ever shown as a Python repr
(``None``, ``{}``, nested lists): ``render_value`` turns each into text, a list or a table.
Plots compare measured, simulated (nominal model) and extended model per channel, with units on every axis.
"""

from __future__ import annotations

import html
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, TypeGuard

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import analysis.diagnose.compare as compare  # noqa: E402

if TYPE_CHECKING:
    from analysis.diagnose.run import Diagnosis

#: how a cause reads in the verdict line
CAUSE_TEXT = {
    "none": "No change found: the nominal model explains the data down to the noise",
    "unexplained": "Unexplained: the nominal model does not explain the data, and no candidate cause does",
}
#: result keys whose meaning a label cannot guess from the name
KEY_TEXT = {
    "autocorr_fraction_outside_99": "share of autocorrelation lags outside the 99 % bound (–)",
    "max_crosscorr": "largest |cross-correlation| with each input: value (–), lag (s)",
    "bound_99": "99 % bound for white noise (–)",
    "coherence_mean_0_10hz": "mean coherence ground → top floor, 0.3–10 Hz (–)",
    "residual_tests": "residual tests (held-out part)",
    "modes_measured": "modes, measured (ground → top-floor transfer)",
    "modes_nominal_sim": "modes, nominal simulation",
    "modes_nominal_model": "modes of the nominal frame",
    "modes_identified": "modes identified from the data",
    "modes_extended_model": "modes of the extended frame",
    "frame_identification": "frame identified from the data (factors on the nominal values)",
    "noise_sigma": "noise sigma (channel unit)",
}
#: comparison keys shown in their own section (everything else goes to "Details")
_SECTIONED = {"channels", "split", "mode"}
_CHANNEL_RE = re.compile(r"(accel_\d+_mps2|disp_\d+_m|damper_\w+?_(force_N|cmd_V)|ground_accel_mps2)")
_UNIT_RE = re.compile(r"_(mps2|m|N|V|s|Hz|kN|mm)$")
UNITS = {"mps2": "m/s²", "m": "m", "N": "N", "V": "V", "s": "s", "Hz": "Hz", "kN": "kN", "mm": "mm"}

CSS = """body{font-family:system-ui,sans-serif;max-width:1150px;margin:auto;padding:0 1em;color:#222}
h1{font-size:1.5em} h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.4em 0} td,th{padding:3px 10px;border-bottom:1px solid #e2e2e2;
text-align:left;vertical-align:top} th{background:#f4f4f4} td.num{text-align:right;font-variant-numeric:tabular-nums}
.verdict{border:2px solid #345;border-radius:6px;padding:.6em 1em;background:#f3f7fb}
.verdict .cause{font-size:1.35em;font-weight:600} .gain{font-size:1.1em}
.warn{border:2px solid #c70;background:#fff6e8;border-radius:6px;padding:.4em 1em}
figure{margin:1em 0} figcaption{color:#555;font-size:.9em} img{max-width:100%}"""


# -- values as text ----------------------------------------------------------------------------------------------
def label(key: str) -> str:
    """A readable label for a result key or a channel name: accel_3_mps2 -> floor 3 acceleration (m/s²)."""
    if key in KEY_TEXT:
        return KEY_TEXT[key]
    m = re.fullmatch(r"accel_(\d+)_mps2", key)
    if m:
        return f"floor {m.group(1)} acceleration (m/s²)"
    m = re.fullmatch(r"disp_(\d+)_m", key)
    if m:
        return f"floor {m.group(1)} displacement (m)"
    m = re.fullmatch(r"damper_(\w+?)_(force_N|cmd_V)", key)
    if m:
        return f"damper {m.group(1)} " + ("force (N)" if m.group(2) == "force_N" else "command (V)")
    if key == "ground_accel_mps2":
        return "ground acceleration (m/s²)"
    unit = _UNIT_RE.search(key)
    text = key[:unit.start()] if unit else key
    text = text.replace("nrmse", "NRMSE").replace("_", " ")
    return f"{text} ({UNITS[unit.group(1)]})" if unit else text


def fmt_number(x: float | int) -> str:
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if not math.isfinite(x):
        return "—" if math.isnan(x) else ("∞" if x > 0 else "−∞")
    if x == 0:
        return "0"
    return f"{x:.4g}"


def _is_number(v: object) -> TypeGuard[int | float]:
    return isinstance(v, int | float) and not isinstance(v, bool)


def render_value(v: object) -> str:
    """HTML for any JSON value: text, a number, a comma list, a table of rows or of key/value pairs."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if _is_number(v):
        return fmt_number(v)
    if isinstance(v, str):
        return html.escape(label(v) if _CHANNEL_RE.fullmatch(v) else v) if v else "—"
    if isinstance(v, dict):
        if v and all(isinstance(x, dict) for x in v.values()):  # e.g. per-channel results: one row per key
            return rows_table([{"": k, **x} for k, x in v.items()])
        return kv_table(v) if v else "none"
    if isinstance(v, list | tuple):
        if not v:
            return "none"
        if all(_is_number(x) or isinstance(x, str) for x in v):
            return ", ".join(render_value(x) for x in v)
        if all(isinstance(x, dict) for x in v):
            return rows_table(v)
        return "<ol>" + "".join(f"<li>{render_value(x)}</li>" for x in v) + "</ol>"
    return html.escape(str(v))


def kv_table(d: dict) -> str:
    rows = "".join(f"<tr><th>{html.escape(label(str(k)))}</th><td{_num_class(v)}>{render_value(v)}</td></tr>"
                   for k, v in d.items())
    return f"<table>{rows}</table>"


def rows_table(rows: Sequence[dict], first: str = "") -> str:
    """A table whose columns are the union of the rows' keys (in first-seen order)."""
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    head = (f"<th>{html.escape(first)}</th>" if first else "") + "".join(f"<th>{html.escape(label(k))}</th>"
                                                                        for k in keys)
    body = "".join("<tr>" + "".join(f"<td{_num_class(r.get(k))}>{_cell(k, r.get(k))}</td>" for k in keys)
                   + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _cell(key: str, v: object) -> str:
    if key in ("cause", "") and isinstance(v, str):
        return html.escape(label(v) if _CHANNEL_RE.fullmatch(v) else v.replace("_", " "))
    return render_value(v)


def _num_class(v: object) -> str:
    return ' class="num"' if _is_number(v) else ""


def _modes(v: object) -> str | None:
    """[[f_Hz, zeta], ...] as a small table; None if v is not that shape."""
    if not isinstance(v, list) or not v or not all(isinstance(m, list | tuple) and len(m) == 2
                                                   and all(_is_number(x) for x in m) for m in v):
        return None
    rows = "".join(f"<tr><td>{i + 1}</td><td class='num'>{fmt_number(f)}</td><td class='num'>{fmt_number(z)}</td>"
                   "</tr>" for i, (f, z) in enumerate(v))
    return f"<table><tr><th>mode</th><th>frequency (Hz)</th><th>damping ratio ζ (–)</th></tr>{rows}</table>"


# -- the page ------------------------------------------------------------------------------------------------------
def verdict_html(result: dict, heading: str = "Verdict") -> str:
    """The cause with its location, frequency and parameters, and the held-out gain, as one box."""
    cause = str(result.get("cause", "unexplained"))
    words = CAUSE_TEXT.get(cause, cause.replace("_", " "))
    where = [f"at {html.escape(str(result['location']))}" if result.get("location") else "",
             f"near {fmt_number(result['frequency_hz'])} Hz" if _is_number(result.get("frequency_hz")) else ""]
    parts = [f'<div class="cause">{html.escape(heading)}: {html.escape(words)} {" ".join(w for w in where if w)}'
             "</div>"]
    params = result.get("parameters") or {}
    if params:
        parts.append("<p><b>Parameters</b></p>" + kv_table(params))
    gain = result.get("gain") or {}
    if gain:
        metric = str(gain.get("metric", "error")).upper()
        before, after, imp = gain.get("before"), gain.get("after"), gain.get("improvement")
        text = (f"Gain on the held-out data: {metric} {render_value(before)} &rarr; {render_value(after)}"
                + (f" ({fmt_number(100 * imp)} % better)" if _is_number(imp) else ""))
        parts.append(f'<p class="gain">{text}</p>')
    if result.get("evidence"):
        parts.append(f"<p><b>Evidence:</b> {render_value(result['evidence'])}</p>")
    return '<div class="verdict">' + "".join(parts) + "</div>"


def render_html(result: dict, figures: Sequence[tuple[str, str, str]] = (), title: str = "quakeloop diagnose") -> str:
    """The whole page from the JSON result; figures are (heading, PNG file name, caption)."""
    comparison = dict(result.get("comparison") or {})
    out = [f'<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
           f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>", verdict_html(result)]
    if isinstance(result.get("damper"), dict):
        out.append("<h2>Damper</h2>" + verdict_html(result["damper"], "Damper verdict"))
    elif comparison.get("channels") and not any("force" in c for c in comparison["channels"]):
        out.append("<p>No damper force was measured: structure and damper were judged together.</p>")
    warnings = result.get("warnings") or []
    if warnings:
        out.append('<div class="warn"><b>Warnings</b><ul>' + "".join(f"<li>{render_value(w)}</li>" for w in warnings)
                   + "</ul></div>")
    if result.get("extension_effects") is not None:
        effects = result["extension_effects"]
        out.append(f"<p><b>Extended model</b> (nominal model plus the cause): {render_value(effects)}</p>")
    split = comparison.get("split")
    if split is not None or comparison.get("mode"):
        out.append("<h2>How the data were split</h2>")
        if comparison.get("mode"):
            out.append(f"<p>{render_value(comparison['mode'])}</p>")
        if split is not None:
            out.append(render_value(split))
    if result.get("ranked"):
        out.append("<h2>Candidate causes, ranked</h2><p>Score: held-out whitened residual (1 = noise only; lower "
                   "is better).</p>" + rows_table(result["ranked"]))
    channels = comparison.get("channels")
    if isinstance(channels, dict) and channels:
        out.append("<h2>Per channel: measured against simulated (nominal) and extended model</h2>"
                   + rows_table([{"channel": label(c), **v} for c, v in channels.items()]))
    details = {k: v for k, v in comparison.items() if k not in _SECTIONED}
    if details:
        out.append("<h2>Details</h2><table>")
        for k, v in details.items():
            out.append(f"<tr><th>{html.escape(label(k))}</th><td>{_modes(v) or render_value(v)}</td></tr>")
        out.append("</table>")
    for heading, name, caption in figures:
        out.append(f'<h2>{html.escape(heading)}</h2><figure><img src="{html.escape(name)}" '
                   f'alt="{html.escape(heading)}"><figcaption>{html.escape(caption)}</figcaption></figure>')
    if _is_number(result.get("seconds")):
        out.append(f"<p><small>Diagnosis computed in {fmt_number(result['seconds'])} s.</small></p>")
    out.append("</body></html>")
    return "\n".join(out)


def write_report(diag: Diagnosis, out_dir: str | Path, title: str = "quakeloop diagnose") -> Path:
    """Write index.html + PNGs + diagnosis.json into out_dir; returns the HTML path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = diag.to_json()
    (out / "diagnosis.json").write_text(json.dumps(result, indent=2))
    figures = [
        ("Time histories", _time_histories(diag, out / "time_histories.png").name,
         "The first 4 s of the held-out part: measured (black), simulated with the nominal model (blue), the "
         "extended model (red, dashed), per channel."),
        ("Spectra", _spectra(diag, out / "spectra.png").name,
         "Welch power spectral density of each floor acceleration: measured, nominal, extended, and the nominal "
         "model's residual (measured − nominal)."),
        ("Transfer function", _transfer(diag, out / "transfer.png").name,
         "Ground → top-floor acceleration: magnitude of the transfer function and the measured coherence."),
        ("Residual tests", _residuals(diag, out / "residuals.png").name,
         "Whiteness of the residual on the worst channel: autocorrelation and cross-correlation with the inputs, "
         "with 99 % bounds for white noise (dashed). Inside the bounds: nothing left to explain."),
    ]
    path = out / "index.html"
    path.write_text(render_html(result, figures, title))
    return path


# -- plots -----------------------------------------------------------------------------------------------------------
def _held(diag: Diagnosis) -> tuple[slice, np.ndarray]:
    n = len(diag.ctx.ground)
    t = np.arange(n) * diag.ctx.dt_s
    return slice(diag.n_fit, n), t


def _time_histories(diag: Diagnosis, path: Path) -> Path:
    ev, ext = diag.evaluator, diag.extended_pred
    chans = [c for c in diag.ctx.channels if c.startswith(("accel", "disp", "damper"))]
    sl, t = _held(diag)
    w = slice(sl.start, min(sl.stop, sl.start + int(4.0 / diag.ctx.dt_s)))
    fig, axes = plt.subplots(len(chans), 1, figsize=(10, 2.1 * len(chans)), sharex=True, squeeze=False)
    for ax, c in zip(axes[:, 0], chans, strict=True):
        ax.plot(t[w], ev.meas[c][w], "k", lw=0.8, label="measured")
        ax.plot(t[w], ev.base_full[c][w], "C0", lw=0.8, label="simulated (nominal)")
        ax.plot(t[w], ext[c][w], "C3--", lw=0.8, label="extended model")
        ax.set_ylabel(label(c).replace(" (", "\n("), fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1, 0].set_xlabel("time (s), held-out part")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _spectra(diag: Diagnosis, path: Path) -> Path:
    ev, ext = diag.evaluator, diag.extended_pred
    fs = 1.0 / diag.ctx.dt_s
    chans = [c for c in diag.ctx.channels if c.startswith("accel")]
    fig, axes = plt.subplots(1, len(chans), figsize=(4 * len(chans), 3.4), squeeze=False)
    for ax, c in zip(axes[0], chans, strict=True):
        for x, style, lab in ((ev.meas[c], "k", "measured"), (ev.base_full[c], "C0", "simulated (nominal)"),
                              (ext[c], "C3--", "extended model"),
                              (ev.meas[c] - ev.base_full[c], "C2:", "residual (measured − nominal)")):
            f, p = compare.welch(x, fs)
            ax.semilogy(f, p, style, lw=0.8, label=lab)
        ax.set_xlim(0, min(40, fs / 2))
        ax.set_title(label(c), fontsize=9)
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel("PSD ((m/s²)²/Hz)")
        ax.grid(alpha=0.3)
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
    for y, style, lab in ((ev.meas[top], "k", "measured"), (ev.base_full[top], "C0", "simulated (nominal)"),
                          (ext[top], "C3--", "extended model")):
        f, H, coh = compare.transfer(ctx.ground, y, fs)
        a1.semilogy(f, np.abs(H), style, lw=0.8, label=lab)
        if lab == "measured":
            a2.plot(f, coh, "k", lw=0.8)
    a1.set_ylabel(f"|H| ground → floor {ctx.data.n_floors}\n(m/s² per m/s²)")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    a2.set_ylabel("coherence, measured (–)")
    a2.set_ylim(0, 1.05)
    a2.set_xlabel("frequency (Hz)")
    a2.set_xlim(0, min(30, fs / 2))
    a2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _residuals(diag: Diagnosis, path: Path) -> Path:
    ev, ctx = diag.evaluator, diag.ctx
    sl, _ = _held(diag)
    channels = diag.comparison["channels"]
    worst = max(ctx.channels, key=lambda c: channels[c]["nrmse_heldout_nominal"])
    inputs = {"ground_accel_mps2": ctx.ground[sl]}
    for j, d in enumerate(ctx.system.damper_names):
        if ctx.has_cmd:
            inputs[f"damper_{d}_cmd_V"] = ctx.cmd_sent[sl, j]
    fs = 1.0 / ctx.dt_s
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for name, pred, style in (("nominal", ev.base_full, "C0"), ("extended", diag.extended_pred, "C3")):
        rt = compare.residual_test(worst, ev.meas[worst][sl] - pred[worst][sl], inputs, fs)
        half = len(rt.lags) // 2
        axes[0].plot(rt.lags[half:], rt.auto[half:], style, lw=0.9, label=f"{name} model")
        for k, c in rt.cross.items():
            axes[1].plot(rt.lags, c, style, lw=0.8, alpha=1.0 if k.startswith("ground") else 0.5,
                         label=f"{name} model × {label(k)}")
    for ax in axes:
        ax.axhline(rt.bound, color="grey", ls="--", lw=0.8, label="99 % bound, white noise")
        ax.axhline(-rt.bound, color="grey", ls="--", lw=0.8)
        ax.set_xlabel("lag (s)")
        ax.set_ylabel("normalised correlation (–)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_title(f"residual autocorrelation, {label(worst)}", fontsize=9)
    axes[1].set_title("cross-correlation of the residual with the inputs", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
