"""The per-run report: one self-contained HTML page (no script, no external resource:
every figure is inline SVG drawn by matplotlib), from what the store holds.

`render_report(run, observations)` is all it takes:

- `run`: the run's row as `Store.get_run` returns it (and `GET /api/v1/calibrations/{id}`
  serves it): id, state, phase, options, requested_by, created_at, started_at,
  finished_at, result (runner.summarize's dict, or None), failure, applied.
- `observations`: `Store.observations(run_id)` (or `GET .../{id}/observations`).

It returns the page as a string; it is CPU-bound (the figures): call it off the event
loop. `report_from_state(directory, run_id)` reads a daemon's state directory (read
only, beside a running daemon) and renders, for an offline `uscald report`.

The figures are made with matplotlib's object-oriented API (a Figure per plot, never
pyplot: no global figure state, so renders in worker threads do not interfere) and
saved as SVG; each SVG's ids get a prefix of their own so that several can share a page.
"""

from __future__ import annotations

import html
import io
import json
import math
import re
import threading
import time
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from uscald import __version__

if TYPE_CHECKING:
    from matplotlib.figure import Figure

JOINTS = ("J1", "J2", "J3", "J4", "J5", "J6")
# Text stays text in the SVG (a third faster, a third smaller than glyph outlines): set
# through matplotlib's global rcParams, so one render at a time in this process.
_RENDERING = threading.Lock()
_RC: Any = {"svg.fonttype": "none"}
PHASE_COLOURS = {"preflight": "#7f7f7f", "teach": "#9467bd", "coarse": "#1f77b4",
                 "fine": "#2ca02c", "solve": "#ff7f0e", "validate": "#d62728",
                 "verify": "#8c564b"}


# ------------------------------------------------------------------ formatting
def esc(value: object) -> str:
    """Any value as HTML text, escaped (quotes too: safe inside attributes)."""
    return html.escape(str(value), quote=True)


def num(value: Any, fmt: str = ".4g", unit: str = "") -> str:
    """A number for the page ('-' for none, the word for a non-finite one)."""
    if value is None:
        return "-"
    try:
        v = float(value)
    except (TypeError, ValueError):
        return esc(value)
    if math.isnan(v):
        return "n/a"
    if math.isinf(v):
        return "infinite" if v > 0 else "-infinite"
    return esc(f"{round(v) if fmt.endswith('d') else v:{fmt}}{unit}")


def when(t: float | None) -> str:
    if t is None:
        return "-"
    return datetime.fromtimestamp(float(t), UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], cls: str = "") -> str:
    """`header` is plain text (escaped here); each cell of `rows` is HTML already."""
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    thead = f"<thead><tr>{head}</tr></thead>" if any(header) else ""
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    c = f' class="{esc(cls)}"' if cls else ""
    return f"<table{c}>{thead}<tbody>{body}</tbody></table>"


# ------------------------------------------------------------------ figures
class _Figures:
    """Matplotlib figures to inline SVG, each with ids of its own."""

    def __init__(self) -> None:
        self.n = 0

    def new(self, w_in: float, h_in: float,
            layout: Literal["constrained"] | None = "constrained") -> Figure:
        from matplotlib.figure import Figure

        return Figure(figsize=(w_in, h_in), layout=layout)

    def svg(self, fig: Figure, alt: str) -> str:
        """The figure inline, in a <figure> with `alt` as its caption."""
        text = self.svg_text(fig, alt)
        return f'<figure class="plot">{text}<figcaption>{esc(alt)}</figcaption></figure>'

    def svg_text(self, fig: Figure, alt: str) -> str:
        self.n += 1
        buf = io.StringIO()
        fig.savefig(buf, format="svg", metadata={"Date": None})
        text = buf.getvalue()
        text = text[text.index("<svg"):]
        text = re.sub(r"<metadata>.*?</metadata>", "", text, flags=re.S)
        p = f"fig{self.n}-"
        text = re.sub(r'\bid="([^"]+)"', lambda m: f'id="{p}{m.group(1)}"', text)
        text = re.sub(r'href="#([^"]+)"', lambda m: f'href="#{p}{m.group(1)}"', text)
        text = re.sub(r"url\(#([^)]+)\)", lambda m: f"url(#{p}{m.group(1)})", text)
        # an accessible name, and the size left to the page's CSS
        return text.replace("<svg ", f'<svg role="img" aria-label="{esc(alt)}" ', 1)


def _offsets_figure(f: _Figures, result: Mapping[str, Any]) -> str:
    off = [float(result["offsets_deg"][j]) for j in JOINTS]
    sig = [float(result["offset_sigma_deg"][j]) for j in JOINTS]
    fig = f.new(9.0, 3.0)
    a, b = fig.subplots(1, 2)
    x = range(len(JOINTS))
    a.errorbar(x, off, yerr=[2 * s for s in sig], fmt="o", capsize=4, color="#1f77b4")
    a.axhline(0.0, color="0.6", lw=0.8)
    a.set_xticks(list(x), JOINTS)
    a.set_ylabel("offset (deg)")
    a.set_title("joint offsets, 2-sigma bars", fontsize=10)
    b.bar(x, [1e3 * s for s in sig], color="#ff7f0e")
    b.set_xticks(list(x), JOINTS)
    b.set_ylabel("sigma (mdeg)")
    b.set_title("offset sigma (1 sigma)", fontsize=10)
    return f.svg(fig, "Joint offsets with their 2-sigma bars; each offset's sigma")


def _residuals_figure(f: _Figures, result: Mapping[str, Any],
                      observations: Sequence[Mapping[str, Any]]) -> str:
    res = result["residuals"]
    rows = res.get("per_observation") or []
    units = res.get("units") or ["deg", "deg", "mm"]
    phases = [str(o["phase"]) for o in observations]
    if len(phases) != len(rows):  # the observations the solve used, in order
        phases = ["?"] * len(rows)
    fig = f.new(9.0, 5.5)
    axes = fig.subplots(3, 1, sharex=True)
    labels = (f"along tangent 1 ({units[0]})", f"along tangent 2 ({units[1]})",
              f"water path ({units[2]})")
    for k, ax in enumerate(axes):
        for ph in dict.fromkeys(phases):
            idx = [i for i, p in enumerate(phases) if p == ph]
            ax.scatter(idx, [rows[i][k] for i in idx], s=14, label=ph,
                       color=PHASE_COLOURS.get(ph, "k"))
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.set_ylabel(labels[k], fontsize=8)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
    axes[0].set_title("residuals per observation (beam direction: angle; distance: mm)",
                      fontsize=10)
    axes[0].legend(fontsize=7, ncols=6, loc="upper right")
    axes[-1].set_xlabel("observation")
    return f.svg(fig, "Residuals of each observation: the beam's two angles to the face "
                 f"normal ({units[0]}) and the water path ({units[2]})")


def _singular_figure(f: _Figures, obs: Mapping[str, Any]) -> str:
    sv = [float(s) for s in obs.get("singular_values") or []]
    fig = f.new(5.0, 2.6)
    ax = fig.subplots()
    ax.bar(range(1, len(sv) + 1), sv, color="#9467bd")
    ax.set_yscale("log")
    ax.set_xlabel("direction")
    ax.set_ylabel("singular value")
    ax.set_title("identification Jacobian (unit-norm columns)", fontsize=10)
    return f.svg(fig, "Singular values of the identification Jacobian: a small one is a "
                 "poorly observed direction")


def _amplitude_maps_figure(f: _Figures, observations: Sequence[Mapping[str, Any]]) -> str:
    maps = [(o, o.get("amplitude_map") or []) for o in observations]
    maps = [(o, m) for o, m in maps if m]
    if not maps:
        return "<p>No echo-search samples were stored for this run.</p>"
    cols = 10
    nrow = math.ceil(len(maps) / cols)
    vmax = max(float(s[2]) for _, m in maps for s in m) or 1.0
    # small multiples without tick labels and with a fixed layout: text layout is what
    # costs (a constrained layout of 60 labelled axes takes seconds)
    fig = f.new(12.0, 1.3 * nrow + 0.5, layout=None)
    fig.subplots_adjust(left=0.01, right=0.92, bottom=0.02, top=1 - 0.35 / (1.3 * nrow + 0.5),
                        wspace=0.08, hspace=0.35)
    axes = fig.subplots(nrow, cols, squeeze=False)
    sc = None
    for i, ax in enumerate(axes.flat):
        ax.set_xticks([])
        ax.set_yticks([])
        if i >= len(maps):
            ax.set_axis_off()
            continue
        o, m = maps[i]
        xs = [float(s[0]) for s in m]
        ys = [float(s[1]) for s in m]
        amp = [float(s[2]) for s in m]
        sc = ax.scatter(xs, ys, c=amp, s=7, cmap="viridis", vmin=0.0, vmax=vmax)
        best = max(range(len(amp)), key=amp.__getitem__)
        ax.plot([xs[best]], [ys[best]], "r+", ms=7)
        span = max(max(map(abs, xs)), max(map(abs, ys)), 1e-3)
        ax.set_xlim(-1.1 * span, 1.1 * span)
        ax.set_ylim(-1.1 * span, 1.1 * span)
        ax.set_aspect("equal")
        ax.set_title(f"#{o['index']} f{o['face']} {o['phase']} +-{span:.2g}", fontsize=6,
                     pad=2)
    if sc is not None:
        cax = fig.add_axes((0.935, 0.1, 0.012, 0.8))
        fig.colorbar(sc, cax=cax, label="amplitude (%FSH)")
    return f.svg(fig, "Echo-search amplitude maps: each observation's samples at beam "
                 "tilts about the predicted normal (x and y, the title gives the extent "
                 "in deg), colour the echo's amplitude; + the strongest")


def _verification_figure(f: _Figures, ver: Mapping[str, Any]) -> str:
    t = ver.get("targets_mm")
    if not t:
        return ""
    before, after = ver["before_mm"], ver["after_mm"]
    fig = f.new(11.0, 4.8)
    kind = "measured" if ver.get("measured") else "predicted, 2 sigma"
    for k, (vec, name) in enumerate(((before, "before (as this run's offsets say)"),
                                     (after, f"after ({kind}, along the face normal)"))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        mags = [math.sqrt(sum(c * c for c in v)) for v in vec]
        top = max(mags) if mags else 0.0
        scale = 40.0 / top if top > 0 else 1.0  # the longest arrow 40 mm on the plot
        xs, ys, zs = ([float(p[i]) for p in t] for i in range(3))
        u, v, w = ([float(d[i]) * scale for d in vec] for i in range(3))
        # one scale on all three axes, the arrows' tips inside
        pts = [*zip(xs, ys, zs, strict=True),
               *zip(*(map(sum, zip(a, b, strict=True)) for a, b in
                      ((xs, u), (ys, v), (zs, w))), strict=True)]
        lo = [min(p[i] for p in pts) for i in range(3)]
        hi = [max(p[i] for p in pts) for i in range(3)]
        half = max(h - low for h, low in zip(hi, lo, strict=True)) / 2 or 1.0
        for i, setlim in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
            mid = (lo[i] + hi[i]) / 2
            setlim(mid - half, mid + half)
        ax.set_box_aspect((1.0, 1.0, 1.0))
        ax.scatter(xs, ys, zs, s=8, color="k")
        ax.quiver(xs, ys, zs, u, v, w, color="#d62728" if k == 0 else "#2ca02c",
                  arrow_length_ratio=0.25, linewidth=1.0)
        ax.set_title(f"{name}\nmax {top:.4g} mm, arrows x{scale:.3g}", fontsize=9)
        ax.set_xlabel("x (mm)", fontsize=7)
        ax.set_ylabel("y (mm)", fontsize=7)
        ax.set_zlabel("z (mm)", fontsize=7)
        ax.tick_params(labelsize=6)
    return f.svg(fig, "Deviation of the tool point at the verification poses (30 mm above "
                 "the top face) before and after the correction, as in the paper's Fig. 6")


def _water_path_figure(f: _Figures, observations: Sequence[Mapping[str, Any]]) -> str:
    fig = f.new(9.0, 2.6)
    ax = fig.subplots()
    for ph in dict.fromkeys(str(o["phase"]) for o in observations):
        sel = [o for o in observations if o["phase"] == ph]
        ax.errorbar([o["index"] for o in sel], [o["water_path_mm"] for o in sel],
                    yerr=[o["water_path_sigma_mm"] for o in sel], fmt="o", ms=3, label=ph,
                    color=PHASE_COLOURS.get(ph, "k"))
    ax.set_xlabel("observation")
    ax.set_ylabel("water path (mm)")
    ax.legend(fontsize=7, ncols=6)
    return f.svg(fig, "Water path of each observation at normal incidence (mm)")


# the status page's plot is read on a cell PC's screen: no text under this (pt; the page
# shows the SVG at about its own size, 96 px/in: 11 pt is 14.7 px)
HISTORY_FONT_PT = 11.0


def offsets_history_svg(runs: Sequence[Mapping[str, Any]],
                        corrections: Sequence[Mapping[str, Any]]) -> str:
    """The status page's plot: the arm's offsets relative to the factory zero as each
    succeeded run found them (the correction it measured on top of plus its offsets, deg,
    2-sigma bars) over time, so that runs before and after an apply read on one scale;
    below, the controller's correction per version. One legend beside the axes, never
    over the data. A standalone SVG document."""
    import matplotlib

    with _RENDERING, matplotlib.rc_context({**_RC, "font.size": HISTORY_FONT_PT}):
        return _history(runs, corrections)


def relative_to_factory_deg(result: Mapping[str, Any], j: int) -> float:
    """A run's offset of joint j relative to the factory zero: the correction it was
    measured on top of plus what it found (runs of an older history have no
    correction_before: measured on the factory zero)."""
    before = (result.get("correction_before") or {}).get("values_deg") or [0.0] * len(JOINTS)
    return float(before[j]) + float(result["offsets_deg"][JOINTS[j]])


def _history(runs: Sequence[Mapping[str, Any]], corrections: Sequence[Mapping[str, Any]]) -> str:
    f = _Figures()
    return f.svg_text(history_figure(f, runs, corrections), "Offsets history: offsets "
                      "relative to the factory zero by run, and the controller's "
                      "correction by version")


def history_figure(f: _Figures, runs: Sequence[Mapping[str, Any]],
                   corrections: Sequence[Mapping[str, Any]]) -> Figure:
    fig = f.new(7.6, 5.8)
    a, b = fig.subplots(2, 1, sharex=False)
    done = sorted((r for r in runs if r.get("state") == "succeeded" and r.get("result")),
                  key=lambda r: float(r.get("finished_at") or r["created_at"]))
    # runs in order along x (evenly: calibrations come in bursts), dated on the ticks
    xs = list(range(len(done)))
    vs = [int(c["version"]) for c in corrections]
    for j, name in enumerate(JOINTS):
        ys = [relative_to_factory_deg(r["result"], j) for r in done]
        es = [2 * float(r["result"]["offset_sigma_deg"][name]) for r in done]
        a.errorbar(xs, ys, yerr=es, fmt="o-", ms=4, capsize=2, label=name, color=f"C{j}")
        b.step(vs, [float(c["values_deg"][j]) for c in corrections], where="post",
               marker="o", ms=4, color=f"C{j}", label=name)
    a.set_ylabel("offset (deg)")
    a.set_title("offsets relative to the factory zero, by run (correction + offsets)"
                if done else "no succeeded run yet", fontsize=HISTORY_FONT_PT)
    if done:
        step = max(1, math.ceil(len(done) / 5))
        ticks = xs[::step]
        a.set_xticks(ticks, [when(done[i].get("finished_at") or done[i]["created_at"])[5:16]
                             for i in ticks])
        a.set_xlim(-0.5, len(done) - 0.5)
    else:
        a.set_xticks([])
    b.set_xlabel("correction version")
    b.set_ylabel("correction (deg)")
    b.set_title("the controller's correction by version", fontsize=HISTORY_FONT_PT)
    if vs:
        from matplotlib.ticker import MaxNLocator

        if len(vs) <= 12:
            b.set_xticks(vs)
        else:
            b.xaxis.set_major_locator(MaxNLocator(integer=True))
        b.set_xlim(min(vs) - 0.5, max(vs) + 0.5)
    for ax in (a, b):  # every text of it, not only where the rc reaches
        ax.tick_params(labelsize=HISTORY_FONT_PT)
        for t in (ax.xaxis.label, ax.yaxis.label, ax.yaxis.get_offset_text(),
                  ax.xaxis.get_offset_text()):
            t.set_fontsize(HISTORY_FONT_PT)
    handles, labels = (a if done else b).get_legend_handles_labels()
    if handles:  # one legend for both (a joint's colour is the same in each), outside
        fig.legend(handles, labels, loc="outside right upper", fontsize=HISTORY_FONT_PT,
                   title="joint", title_fontsize=HISTORY_FONT_PT)
    return fig


# ------------------------------------------------------------------ the page
_CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:72em;color:#222;
padding:0 1em}
h1{font-size:1.4em}h2{font-size:1.15em;border-bottom:1px solid #ccc;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em}
td,th{border:1px solid #ccc;padding:.2em .5em;text-align:right;vertical-align:top}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}
.state{font-weight:bold;padding:.1em .5em;border-radius:.3em;color:#fff;background:#555}
.succeeded{background:#2a7d2a}.failed,.interrupted{background:#b22}.cancelled{background:#a60}
.running,.queued{background:#247}
.failure{border:2px solid #b22;background:#fdecec;padding:.6em 1em;white-space:pre-wrap}
.pass{color:#2a7d2a}.fail{color:#b22;font-weight:bold}
figure.plot{margin:.8em 0}figure.plot svg{max-width:100%;height:auto}
figcaption{font-size:.85em;color:#555}
.obs td{font-size:.85em}pre{white-space:pre-wrap}
"""


def _header(run: Mapping[str, Any]) -> str:
    state = str(run.get("state"))
    rows = [
        ("run", esc(run.get("id"))),
        ("state", f'<span class="state {esc(state)}">{esc(state)}</span>'),
        ("phase", esc(run.get("phase") or "-")),
        ("requested by", esc(run.get("requested_by") or "-")),
        ("options", esc(json.dumps(run.get("options") or {}, sort_keys=True))),
        ("created", when(run.get("created_at"))),
        ("started", when(run.get("started_at"))),
        ("finished", when(run.get("finished_at"))),
        ("observations", num(run.get("observations"), "d")),
    ]
    applied = run.get("applied")
    if applied:
        if "version" in applied:
            rows.append(("applied", esc(f"as correction version {applied['version']} by "
                                        f"{applied.get('by')} at ") + when(applied.get("at"))))
        elif applied.get("failed"):
            rows.append(("applied", esc(f"apply by {applied.get('by')} "
                                        f"{applied.get('state', 'failed')} at ")
                         + when(applied.get("at")) + esc(f": {applied['failed']}")))
        else:
            rows.append(("applied", esc(f"not applied: {applied.get('auto_refused', applied)}")))
    return _table(("", ""), [(esc(k), v) for k, v in rows], "meta")


def _applied_section(applied: Mapping[str, Any] | None) -> str:
    """The verification an apply measured through the devices after its write: both
    passes at each point, their maxima, passed or not, the versions written and after."""
    ver = (applied or {}).get("verification")
    if not ver:
        return ""
    ok = '<span class="pass">passed</span>' if ver.get("passed") else \
        '<span class="fail">FAILED</span>'
    out = ("<h2>Verification measured after the apply</h2><p>" + esc(
        f"The correction written as version {ver.get('version_written')}, then the "
        f"{ver.get('points')} points measured through the devices: the calibrated model's "
        "joints, compensated (judged), max height error ")
        + num(ver.get("max_abs_height_error_mm"), ".4g", " mm") + esc(
        f" against the limit of {ver.get('limit_mm')} mm: ") + ok + esc(
        "; as the cell's own programs reach them (the controller's nominal kinematics "
        "with the correction it holds; not judged), max ")
        + num(ver.get("nominal_max_abs_height_error_mm"), ".4g", " mm") + esc(
        f". The controller holds version {ver.get('version_after')}"
        + (" (the previous values put back)." if ver.get("rolled_back") else ".")) + "</p>")
    hn = ver.get("nominal_height_error_mm") or []
    amp = ver.get("amplitude_ratio") or []
    rows = [(num(i + 1, "d"), num(h, "+.4g"), num(hn[i] if i < len(hn) else None, "+.4g"),
             num(amp[i] if i < len(amp) else None, ".3f"))
            for i, h in enumerate(ver.get("height_error_mm") or [])]
    return out + _table(("point", "height error, compensated (mm)",
                         "height error, controller's kinematics (mm)",
                         "echo amplitude / normal incidence"), rows)


def _offsets_section(result: Mapping[str, Any], applied: Mapping[str, Any] | None) -> str:
    before = result["correction_before"]
    new = result["proposed_correction_deg"]
    # the offsets the correction takes (the deployable ones by default) beside the
    # identified zeros; a run stored before they existed wrote the identified ones
    written = result.get("correction_offsets_deg") or result["offsets_deg"]
    rows = []
    for j, name in enumerate(JOINTS):
        rows.append((esc(name), num(before["values_deg"][j], "+.5f"),
                     num(result["offsets_deg"][name], "+.5f"),
                     num(result["offset_sigma_deg"][name], ".2e"),
                     num(written[name], "+.5f"), num(new[j], "+.5f")))
    out = _table(("joint", f"correction before, v{before['version']} (deg)",
                  "identified offset (deg)", "sigma (deg)", "offset written (deg)",
                  "new correction (deg)"), rows)
    dep = result.get("deployment")
    if dep:
        r, ri = dep["residual"], dep["identified_residual"]
        what = ("the deployable offsets" if dep["correction"] == "deployable"
                else "the identified offsets (cell config: correction = \"identified\")")
        out += ("<p>" + esc(
            f"Written: {what}. Over the cell's scan volume ({dep['poses']} poses), the "
            f"controller's own kinematics with the deployable offsets leave the tool point "
            f"{r['max_mm']:.3f} mm max, {r['rms_mm']:.3f} mm RMS from where the calibrated "
            f"model puts it ({r['orientation_max_deg']:.3f} deg max in orientation); with "
            f"the identified offsets {ri['max_mm']:.3f} mm max, {ri['rms_mm']:.3f} mm RMS. "
            "Joint targets compensated with the calibrated model (uscald compensate) reach "
            "the model's own accuracy.") + "</p>")
    lines = list(result.get("zero_adjustment") or [])
    version = applied.get("version") if applied else None
    written = version is not None
    state = ("written to the controller" if written
             else "not written yet: the values when this run is applied")
    if lines:
        # the lines were made at the run's end, when this correction was only proposed:
        # its persisted version then is not the controller's (an apply persists it)
        lines[0] = re.sub(r"\(persisted: version \d+\)", (
            f"(persisted on the controller as version {version})" if written
            else "(proposed: not written, not persisted)"), lines[0])
    out += (f"<h3>The controller's own zero adjustment ({esc(state)})</h3>"
            f"<pre>{esc(chr(10).join(lines))}</pre>")
    return out


def _checks_section(result: Mapping[str, Any]) -> str:
    rows = [(esc(k["name"]), num(k["value"]), num(k["limit"]),
             '<span class="pass">pass</span>' if k["passed"] else '<span class="fail">FAIL</span>')
            for k in result.get("checks") or []]
    return _table(("check", "value", "limit", ""), rows) if rows else ""


def _observability_section(f: _Figures, result: Mapping[str, Any]) -> str:
    obs = result.get("observability") or {"condition_number": result.get("condition_number")}
    out = _table(("", ""), [
        ("condition number (unit-norm columns)", num(obs.get("condition_number"))),
        ("condition number (prior-scaled)", num(obs.get("prior_condition_number"))),
        ("variance factor", num(result.get("variance_factor"))),
        ("degrees of freedom", num(obs.get("degrees_of_freedom"), "d")),
        ("solver evaluations", num(obs.get("iterations"), "d")),
    ])
    if obs.get("singular_values"):
        out += _singular_figure(f, obs)
    corr = obs.get("correlations") or []
    if corr:
        out += "<h3>Strong correlations</h3>" + _table(
            ("parameter", "parameter", "correlation"),
            [(esc(a), esc(b), num(r, "+.3f")) for a, b, r in corr])
    weak = obs.get("weak") or []
    out += "<h3>Weakly observed directions</h3>" + (
        "<ul>" + "".join(f"<li>{esc(w)}</li>" for w in weak) + "</ul>" if weak
        else "<p>None: every direction is narrowed at least tenfold by the data.</p>")
    params = result.get("parameters") or []
    if params:
        out += "<h3>All identified parameters</h3>" + _table(
            ("parameter", "value", "sigma", "unit"),
            [(esc(p["name"]), num(p["value"], ".6g"), num(p["sigma"], ".3g"), esc(p["unit"]))
             for p in params])
    return out


def _verification_section(f: _Figures, ver: Mapping[str, Any] | None,
                          options: Mapping[str, Any]) -> str:
    if ver is None:
        return "<p>No verification.</p>"
    kind = ("measured" if ver.get("measured") else "predicted (2 sigma, dry run)"
            if options.get("dry_run") else
            "predicted (2 sigma; the run wrote no correction to measure it on)")
    ok = '<span class="pass">within</span>' if ver.get("passed") else \
        '<span class="fail">BEYOND</span>'
    out = (f"<p>{num(ver.get('points'), 'd')} points, height error {esc(kind)}: max "
           f"{num(ver.get('max_abs_height_error_mm'), '.4g', ' mm')}, {ok} the limit of "
           f"{num(ver.get('limit_mm'), 'g', ' mm')}.</p>")
    if ver.get("nominal_max_abs_height_error_mm") is not None:
        out += (f"<p>The same points as the cell's own programs reach them (the "
                f"controller's nominal kinematics with the correction written), measured: "
                f"max height error {num(ver['nominal_max_abs_height_error_mm'], '.4g', ' mm')}"
                " (not judged: the correction holds joint offsets only, the D-H deltas' "
                "share stays).</p>")
    out += _verification_figure(f, ver)
    t = ver.get("targets_mm") or []
    if t:
        rows = []
        for i, p in enumerate(t):
            b = ver["before_mm"][i]
            rows.append((num(i + 1, "d"), *(num(c, ".1f") for c in p),
                         num(math.sqrt(sum(c * c for c in b)), ".4g"),
                         num(ver["height_error_mm"][i], "+.4g")))
        out += _table(("point", "x (mm)", "y (mm)", "z (mm)", "|deviation| before (mm)",
                       "height error after (mm)"), rows)
    return out


def _observations_table(observations: Sequence[Mapping[str, Any]]) -> str:
    rows = []
    for o in observations:
        rows.append((num(o["index"], "d"), esc(o["phase"]), num(o["face"], "d"),
                     esc(" ".join(f"{float(q):.3f}" for q in o["joints_deg"])),
                     num(o["water_path_mm"], ".3f"), num(o["water_path_sigma_mm"], ".2g"),
                     num(o["amplitude_pct"], ".1f"), num(o["precision_deg"], ".4f"),
                     num(o["moves"], "d"), num(o["pulses"], "d"),
                     esc("-" if o.get("acquired") is None else
                         "yes" if o["acquired"] else "no")))
    return _table(("#", "phase", "face", "joints (deg)", "water path (mm)", "sigma (mm)",
                   "amplitude (%FSH)", "precision (deg)", "moves", "pulses", "acquired"),
                  rows, "obs")


def render_report(run: Mapping[str, Any], observations: Sequence[Mapping[str, Any]], *,
                  generated_at: float | None = None) -> str:
    """The report of one run as a self-contained HTML page (see the module's docstring
    for `run` and `observations`). Every string from the run is escaped; the page loads
    nothing (no script, no link, no image file). A run without a result (failed,
    cancelled, interrupted, still running) shows its failure and what was measured."""
    import matplotlib

    with _RENDERING, matplotlib.rc_context(_RC):
        return _render(run, observations, generated_at)


def _render(run: Mapping[str, Any], observations: Sequence[Mapping[str, Any]],
            generated_at: float | None) -> str:
    f = _Figures()
    rid = str(run.get("id"))
    result: Mapping[str, Any] | None = run.get("result")
    parts = [f"<h1>Calibration run {esc(rid)}</h1>", _header(run)]
    if run.get("failure"):
        parts.append(f'<h2>Failure</h2><div class="failure">{esc(run["failure"])}</div>')
    if result:
        parts.append("<h2>Joint offsets and the zero adjustment</h2>")
        parts.append(_offsets_section(result, run.get("applied")))
        parts.append(_offsets_figure(f, result))
        parts.append("<h2>Checks</h2>" + _checks_section(result))
        res = result.get("residuals") or {}
        parts.append(
            f"<h2>Residuals</h2><p>RMS of the angles "
            f"{num(res.get('rms_angle_deg'), '.3g', ' deg')}, of the water paths "
            f"{num(res.get('rms_water_path_mm'), '.3g', ' mm')}; "
            f"{num(result.get('n_observations'), 'd')} observations, "
            f"{num(result.get('missed_poses'), 'd')} planned poses skipped.</p>")
        if res.get("per_observation"):
            parts.append(_residuals_figure(f, result, observations))
        parts.append("<h2>Verification</h2>" + _verification_section(
            f, result.get("verification"), run.get("options") or {}))
        parts.append(_applied_section(run.get("applied")))
        parts.append("<h2>Observability</h2>" + _observability_section(f, result))
        notes = [*(result.get("warnings") or []), *(result.get("notes") or [])]
        if notes:
            parts.append("<h2>Warnings and notes</h2><ul>"
                         + "".join(f"<li>{esc(n)}</li>" for n in notes) + "</ul>")
        parts.append(f"<p>Water temperature "
                     f"{num(result.get('water_temperature_c'), '.2f', ' degC')}; robot time "
                     f"{num(result.get('robot_time_s'), '.0f', ' s')}.</p>")
    else:
        parts.append(f"<p>No result was kept: the run is {esc(run.get('state'))} (phase "
                     f"{esc(run.get('phase') or '-')}). What was measured follows.</p>")
    parts.append(f"<h2>Echo searches ({len(observations)} observations)</h2>")
    parts.append(_amplitude_maps_figure(f, observations))
    if observations:
        parts.append(_water_path_figure(f, observations))
        parts.append("<h2>Observations</h2>" + _observations_table(observations))
    t = time.time() if generated_at is None else generated_at
    parts.append(f"<footer><p>uscald {esc(__version__)}, report generated "
                 f"{when(t)}.</p></footer>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>uscald run {esc(rid)}</title><style>{_CSS}</style></head><body>"
            + "\n".join(parts) + "</body></html>\n")


def report_from_state(directory: Path, run_id: str) -> str:
    """The report of run `run_id` from a daemon's state directory, read only (safe
    beside a running daemon). Raises LookupError naming the run when it is not there,
    and store.StoreError when the directory holds no (readable) history."""
    from uscald.service.store import Store

    store = Store.read_only(directory)
    try:
        run = store._get_run(run_id)
        if run is None:
            raise LookupError(f"run {run_id}: no such run in {store.path}")
        observations = store._observations(run_id)
    finally:
        store.close_read_only()
    return render_report(run, observations)


def render_check_report(check: Mapping[str, Any],
                        observations: Sequence[Mapping[str, Any]]) -> str:
    """A zero check's one-page report (no figure, no script): the verdict and why, the
    estimated change of each joint's zero with its sigma, the test, the observations.
    `check` is Store.get_check's row (GET /api/v1/checks/{id}), `observations`
    Store.check_observations'."""
    cid = check["id"]
    res = check.get("result") or {}
    verdict = check.get("verdict") or check["state"]
    cls = {"unchanged": "succeeded", "moved": "failed", "inconclusive": "cancelled"}.get(
        verdict, check["state"])
    parts = [f"<h1>uscald zero check {esc(cid)} "
             f"<span class=\"state {esc(cls)}\">{esc(verdict)}</span></h1>",
             _table(["", ""], [
                 ["against calibration", esc(check.get("reference_run") or "-")],
                 ["started by", esc(f"{check.get('requested_by') or '-'} "
                                    f"({check.get('trigger')})")],
                 ["created", esc(when(check.get("created_at")))],
                 ["finished", esc(when(check.get("finished_at")))],
                 ["robot time", num(res.get("robot_time_s"), ".1f", " s")],
                 ["poses (missed)", f"{num(res.get('poses'), 'd')} "
                                    f"({num(res.get('missed_poses'), 'd')})"],
                 ["recommendation", esc(res.get("recommendation", "-"))],
                 *([["calibration started", esc(res["calibration_started"])]]
                   if "calibration_started" in res else []),
             ])]
    if check.get("failure"):
        parts.append(f"<div class=\"failure\">{esc(check['failure'])}</div>")
    if res:
        parts.append(f"<p>{esc(res.get('reason', ''))}</p>")
        parts.append("<h2>The test</h2>" + _table(["", ""], [
            ["chi-square of the residuals", num(res.get("statistic"), ".2f")],
            ["limit", num(res.get("limit"), ".2f")],
            ["degrees of freedom", num(res.get("degrees_of_freedom"), "d")],
            ["false-alarm rate", num(res.get("false_alarm_rate"), "g")],
            *([["block shift fitted (mm)", esc(", ".join(f"{v:+.4f}"
                                                        for v in res["block_shift_mm"]))]]
              if "block_shift_mm" in res else []),
        ]))
        ch, sg = res.get("changes_deg", {}), res.get("sigma_deg", {})
        moved = set(res.get("moved_joints", []))
        parts.append("<h2>Estimated change of each joint's zero</h2>" + _table(
            ["joint", "change (deg)", "sigma (deg)", ""],
            [[esc(j), num(ch.get(j), "+.5f"), num(sg.get(j), ".5f"),
              "<span class=\"fail\">moved</span>" if j in moved else ""] for j in JOINTS]))
    parts.append("<h2>Observations</h2>" + _table(
        ["#", "face", "joints (deg)", "water path (mm)", "amplitude (%)", "precision (deg)"],
        [[num(o["index"], "d"), num(o["face"], "d"),
          esc(" ".join(f"{v:.4f}" for v in o["joints_deg"])), num(o["water_path_mm"], ".3f"),
          num(o["amplitude_pct"], ".1f"), num(o["precision_deg"], ".4f")]
         for o in observations], "obs"))
    return (f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>uscald zero check {esc(cid)}</title><style>{_CSS}</style></head><body>"
            + "".join(parts) + f"<p class=\"muted\">uscald {esc(__version__)}</p></body></html>")
