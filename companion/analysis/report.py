"""`--report DIR` of `companion replay`, `validate` and `experiment`: one self-contained HTML page per run — what
was run, its rates, the summary table, DEGRADED in red where it applies, and the figures embedded as PNG (no
network, no script), so the page can be mailed or archived as it is."""

from __future__ import annotations

import base64
import html
import io
import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from companion.analysis import replay_plots

Row = Sequence[object]

CSS = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1400px; color: #222; }
h1 { font-size: 1.4em; margin-bottom: 0.2em; }
h2 { font-size: 1.1em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.degraded { color: #fff; background: #d62728; padding: 0.4em 0.8em; font-weight: bold; display: inline-block; }
.ok { color: #2ca02c; font-weight: bold; }
figure { margin: 1em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; }
pre { background: #f7f7f7; padding: 0.6em; font-size: 0.85em; white-space: pre-wrap; }
"""


def _cell(v: object) -> str:
    if isinstance(v, float):
        text = "–" if not math.isfinite(v) else f"{v:,.4g}" if abs(v) < 1e5 else f"{v:,.0f}"
        return f'<td class="num">{text}</td>'
    if isinstance(v, int):
        return f'<td class="num">{v:,}</td>'
    return f"<td>{html.escape(str(v))}</td>"


def table(header: Row, rows: Iterable[Row]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(_cell(v) for v in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _png(fig_or_path) -> bytes:
    if isinstance(fig_or_path, Path | str):
        return Path(fig_or_path).read_bytes()
    buf = io.BytesIO()
    fig_or_path.savefig(buf, format="png", dpi=90)
    return buf.getvalue()


def page(title: str, *, facts: Sequence[tuple[str, object]], sections: Sequence[tuple[str, str]] = (),
         figures: Mapping[str, object] | None = None, degraded: str | None = None) -> str:  # fmt: skip
    """The HTML text: ``facts`` as a key/value table, ``sections`` (heading, HTML) in order, then ``figures``
    (caption → matplotlib Figure or PNG file), embedded as data: URIs."""
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    if degraded:
        parts.append(f'<p class="degraded">DEGRADED: {html.escape(degraded)}</p>')
    parts.append(table(("", ""), facts))
    for heading, body in sections:
        parts.append(f"<h2>{html.escape(heading)}</h2>{body}")
    if figures:
        parts.append("<h2>Figures</h2>")
        for caption, fig in figures.items():
            data = base64.b64encode(_png(fig)).decode("ascii")
            parts.append(f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
                         f"<figcaption>{html.escape(caption)}</figcaption></figure>")  # fmt: skip
    parts.append("</body></html>")
    return "\n".join(parts)


def write(out_dir: Path, stem: str, text: str) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    p = out_dir / f"{stem}.html"
    tmp = p.with_name(p.name + ".part")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(p)
    return p


# -- replay ---------------------------------------------------------------------------------------------------------
AID_SOURCES = ("gps_pos", "gps_vel", "vision")


def aid_rows(counters: Mapping[str, int]) -> list[Row]:
    """(source, fused, of which after a gate-timeout reset, not fused, why not: reason count, ...) per aid
    source, from the navigator's counters."""
    rows = []
    for src in AID_SOURCES:
        why: Counter = Counter()
        fused = 0
        for k, v in counters.items():
            s, _, reason = k.partition(".")
            if s != src or not v:
                continue
            if reason.startswith("fused"):
                fused += v
            elif reason not in ("keyframe", "waiting_baseline"):
                why[reason] += v
        resets = counters.get(f"{src}.fused_reset", 0)
        text = ", ".join(f"{r} {n:,}" for r, n in why.most_common()) or "–"
        rows.append((src, fused, resets, sum(why.values()), text))
    return rows


def sigma_rows(e) -> list[Row]:
    sd = np.degrees(e.sd_euler_rad)
    return [
        ("roll", float(sd[0]), "deg"),
        ("pitch", float(sd[1]), "deg"),
        ("yaw (heading)", float(sd[2]), "deg"),
        ("position (norm of N, E, D)", float(np.linalg.norm(e.sd_pos_n_m)), "m"),
        ("velocity (norm of N, E, D)", float(np.linalg.norm(e.sd_vel_n_mps)), "m/s"),
        ("gyro bias (norm)", float(np.degrees(np.linalg.norm(e.sd_bias_gyro_rps)) * 3600), "deg/h"),
        ("accelerometer bias (norm)", float(np.linalg.norm(e.sd_bias_accel_mps2) * 1e3), "mm/s²"),
    ]


def _hz(x: float) -> str:
    return f"{x:.1f} Hz" if math.isfinite(x) else "no rate"


def replay_report(res, log: Path, out_dir: Path, *, summary: Sequence[str], references: Mapping[str, Mapping],
                  compare_after: float = 60.0, degraded: str | None = None) -> Path:  # fmt: skip
    """The report page of one replay (``res``: :class:`companion.record.replay.ReplayResult`), named after the log:
    ``summary`` the lines the replay printed, ``references`` its differences to each of the log's references
    (:func:`companion.record.replay.reference_difference`)."""
    svc = res.service
    nav = svc.nav
    vehicle = svc.cfg.vehicle + (f", MAVLink system {svc.target_system}" if svc.target_system is not None else "")
    dur = res.imu.span_s
    facts: list[tuple[str, object]] = [
        ("log", log.name),
        ("format", res.kind),
        ("vehicle", vehicle),
        ("duration (sensor time)", f"{dur:.1f} s"),
        ("IMU", f"{res.imu.n:,} samples, {_hz(res.imu.hz)} ({svc.ingest.message})"),
        ("GPS", f"{res.gps.n:,} messages, {_hz(res.gps.hz)}"),
        ("camera tracks", f"{svc.counters['tracks.received']:,} frames"),
        ("estimates", f"{len(res.estimates):,}"),
        ("filter resets", nav.reset_counter),
        ("truncated", res.truncated or "no"),
    ]
    sections = [("Aid sources: fused and gated (and why)",
                 table(("source", "fused", "of which after a gate-timeout reset", "not fused", "why not"),
                       aid_rows(nav.counters)))]  # fmt: skip
    if res.estimates:
        sections.append(("Final 1σ", table(("state", "1σ", "unit"), sigma_rows(res.estimates[-1][1]))))
    refs = []
    for name, d in references.items():
        if d:
            refs.append((name, *(d[f"{a}_rms_deg"] for a in ("roll", "pitch", "yaw")),
                         *(d[f"{a}_max_deg"] for a in ("roll", "pitch", "yaw")), d["n"]))  # fmt: skip
    if refs:
        head = ("reference", "roll RMS [deg]", "pitch RMS [deg]", "yaw RMS [deg]", "roll max [deg]",
                "pitch max [deg]", "yaw max [deg]", "samples")  # fmt: skip
        sections.append((f"Difference to the log's reference, from {compare_after:g} s after the first estimate",
                         table(head, refs)))  # fmt: skip
    sections.append(("Summary as printed", "<pre>" + html.escape("\n".join(summary)) + "</pre>"))
    figs = replay_plots.figures(res, compare_after, log.name, degraded)
    captions = {
        "state": "Estimated state with ±3σ (yaw unwrapped; dashed orange: filter resets)",
        "position": "Position from the first estimate with ±3σ",
        "track": "North–east track: GPS fixes fused and gated, outages marked",
        "innovations": "Aid-source innovations and test ratios with the gate",
        "reference_difference": "Attitude difference to the log's reference",
    }
    text = page(f"companion replay: {log.name}", facts=facts, sections=sections, degraded=degraded,
                figures={captions.get(k, k): f for k, f in figs.items()})  # fmt: skip
    return write(out_dir, log.name.replace(".", "_"), text)


def metrics_report(out_dir: Path, stem: str, title: str, metrics: Mapping[str, object], figures: Sequence[Path],
                   degraded: str | None = None, facts: Sequence[tuple[str, object]] = (),
                   text: str = "") -> Path:  # fmt: skip
    """A page for `validate` and `experiment`: their facts, the table they printed (``text``), their metrics
    (flattened) and the figures they wrote."""
    rows: list[Row] = []

    def flat(prefix: str, v: object) -> None:
        if isinstance(v, Mapping):
            for k, x in v.items():
                flat(f"{prefix}.{k}" if prefix else str(k), x)
        elif isinstance(v, list | tuple) and len(v) > 8:
            rows.append((prefix, f"{len(v)} values"))
        else:
            rows.append((prefix, v if isinstance(v, int | float | str) else str(v)))

    flat("", metrics)
    figs = {Path(p).name: p for p in figures if Path(p).exists()}
    sections = [("Summary as printed", f"<pre>{html.escape(text)}</pre>")] if text else []
    sections.append(("Metrics", table(("metric", "value"), rows)))
    return write(out_dir, stem, page(title, facts=facts, sections=sections, figures=figs, degraded=degraded))
