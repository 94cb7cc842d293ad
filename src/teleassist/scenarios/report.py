"""The report of a sweep: one self-contained HTML page (plots inside as PNG data) and a markdown twin.

``write_report(results)`` reads the dataset (:func:`~teleassist.scenarios.evaluation.load_results`)
and writes ``<results>/report.html`` and ``<results>/report.md`` (+ ``plots/*.png``):

- the aggregated table: per cell (task, robot, condition, swept values, mode) the number of
  trials, the success rate with its Wilson 95 % interval, and the median [first quartile, third
  quartile] of every other numeric metric the trials returned;
- the README's table (:func:`~teleassist.scenarios.runner.format_table`) when the trials are
  ``run_trial``'s;
- one plot per (metric, swept parameter): the metric against the parameter, a line per mode
  (and per condition and other swept values): success with its Wilson intervals, the other
  metrics as the median with the interquartile band;
- the worst trials (unsuccessful first, then largest ``final_error``), each with the command that
  reproduces it and a link to its HTML replay (written from its kept log; ``replays`` of them).
"""

from __future__ import annotations

import base64
import html
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .evaluation import PARAM_PREFIX, aggregate, evaluation_rows, load_results, metric_columns, param_columns

__all__ = ["markdown_table", "write_report"]


def _num(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (float, np.floating)):
        return f"{v:.3g}"
    return str(v)


def _table_rows(rows: list[dict], metrics: list[str]) -> tuple[list[str], list[list[str]]]:
    if not rows:
        return [], []
    keys = [k for k in rows[0] if k not in ("n", "success_rate", "success_lo", "success_hi") and k not in metrics]
    keys = [k for k in keys if len({str(r.get(k)) for r in rows}) > 1 or k in ("task", "mode", "condition")]
    head = [k[len(PARAM_PREFIX):] if k.startswith(PARAM_PREFIX) else k for k in keys] + ["n"]
    has_success = "success_rate" in rows[0]
    if has_success:
        head.append("success [95 % CI]")
    others = [m for m in metrics if m != "success"]
    head += [f"{m} median [q25, q75]" for m in others]
    body = []
    for r in rows:
        line = [_num(r.get(k)) for k in keys] + [str(r["n"])]
        if has_success:
            line.append(f"{100 * r['success_rate']:.0f} % [{100 * r['success_lo']:.0f}, {100 * r['success_hi']:.0f}]")
        for m in others:
            q = r.get(m, (math.nan,) * 3)
            line.append(f"{_num(q[1])} [{_num(q[0])}, {_num(q[2])}]")
        body.append(line)
    return head, body


def markdown_table(df) -> str:
    """The aggregated table of a results frame (markdown)."""
    metrics = metric_columns(df)
    head, body = _table_rows(aggregate(df), metrics)
    if not head:
        return "(no trials)"
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(b) + " |" for b in body]
    return "\n".join(lines)


def _html_table(head: list[str], body: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    rows = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in b) + "</tr>" for b in body)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{rows}</tbody></table>"


def _series_keys(df, x: str) -> list[str]:
    """Columns whose values split a plot into lines: mode, condition, the other swept keys."""
    keys = ["mode"]
    for k in ["condition", "robot", "task", *param_columns(df)]:
        if k != x and k in df and df[k].nunique(dropna=False) > 1:
            keys.append(k)
    return keys


def _plots(df, out_dir: Path) -> list[tuple[str, Path]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .evaluation import wilson_interval

    params = [p for p in param_columns(df) if df[p].nunique(dropna=True) > 1]
    xs = params or (["condition"] if df["condition"].nunique() > 1 else [])
    metrics = metric_columns(df)
    metrics = ["success"] + [m for m in metrics if m != "success"] if "success" in metrics else metrics
    pngs = []
    out_dir.mkdir(parents=True, exist_ok=True)
    for x in xs:
        numeric = x != "condition" and all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in df[x].dropna())
        levels = sorted(df[x].dropna().unique()) if numeric else list(dict.fromkeys(df[x].dropna()))
        pos = {v: (float(v) if numeric else i) for i, v in enumerate(levels)}
        for m in metrics:
            vals = df[m].astype(float)
            if not np.isfinite(vals).any():
                continue
            fig, ax = plt.subplots(figsize=(5.2, 3.4), dpi=110)
            for name, g in df.groupby(_series_keys(df, x), sort=True, dropna=False):
                label = ", ".join(_num(v) for v in (name if isinstance(name, tuple) else (name,)))
                px, py, lo, hi = [], [], [], []
                for v in levels:
                    c = g[g[x] == v][m].astype(float).to_numpy()
                    if m == "success":
                        if not c.size:
                            continue
                        k = int(np.nansum(c))
                        a, b = wilson_interval(k, c.size)
                        px.append(pos[v]), py.append(k / c.size), lo.append(a), hi.append(b)
                    else:
                        c = c[np.isfinite(c)]
                        if not c.size:
                            continue
                        q = np.percentile(c, [25, 50, 75])
                        px.append(pos[v]), py.append(q[1]), lo.append(q[0]), hi.append(q[2])
                if not px:
                    continue
                line = ax.plot(px, py, "o-", label=label)[0]
                ax.fill_between(px, lo, hi, color=line.get_color(), alpha=0.18, linewidth=0)
            xl = x[len(PARAM_PREFIX):] if x.startswith(PARAM_PREFIX) else x
            ax.set_xlabel(xl)
            ax.set_ylabel("success rate (Wilson 95 %)" if m == "success" else f"{m} (median, IQR)")
            if not numeric:
                ax.set_xticks(range(len(levels)), [str(v) for v in levels], rotation=20)
            if m == "success":
                ax.set_ylim(-0.03, 1.03)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
            ax.set_title(f"{m} vs {xl}", fontsize=10)
            fig.tight_layout()
            path = out_dir / f"{m}_vs_{xl}.png".replace("/", "_")
            fig.savefig(path)
            plt.close(fig)
            pngs.append((f"{m} vs {xl}", path))
    return pngs


def _worst(df, n: int):
    import pandas as pd

    d = df.copy()
    d["_fail"] = ~d["success"].astype(bool) if "success" in d else False
    d["_err"] = pd.to_numeric(d["final_error"], errors="coerce").fillna(np.inf) if "final_error" in d else 0.0
    return d.sort_values(["_fail", "_err"], ascending=[False, False]).head(n)


def _command(r: dict, params: list[str]) -> str:
    sets = " ".join(f"--set {p[len(PARAM_PREFIX):]}={_num(r[p]) if not isinstance(r[p], float) else repr(r[p])}" for p in params)
    dur = r.get("duration_override")
    dur = f" --duration {dur:g}" if isinstance(dur, float) and math.isfinite(dur) else ""
    return f"teleassist run {r['task']} --robot {r['robot']} --mode {r['mode']} --condition {r['condition']} --seed {r['seed']}{dur} {sets}".strip()


def write_report(results: str | os.PathLike, out: str | os.PathLike | None = None, worst: int = 10, replays: int = 3) -> Path:
    """Write the report of a results directory; returns the HTML file's path."""
    results = Path(results)
    df = load_results(results)
    if not len(df) or "mode" not in df:
        raise InputError(f"{results}: no trials in this results directory")
    out = Path(out) if out else results / "report.html"
    out.parent.mkdir(parents=True, exist_ok=True)
    metrics = metric_columns(df)
    head, body = _table_rows(aggregate(df), metrics)
    md = [f"# Sweep report: {', '.join(sorted(df['task'].unique()))}", "", f"{len(df)} trials. Success: rate [Wilson 95 % interval]; other metrics: median [first, third quartile].", ""]
    md.append(markdown_table(df))
    readme_table = None
    try:
        from .runner import format_table

        from .runner import format_orientation_table

        erows = evaluation_rows(df.to_dict("records"))
        readme_table = format_table(erows)
        if format_orientation_table(erows):
            readme_table += "\n\n" + format_orientation_table(erows)
    except (KeyError, TypeError, ValueError):
        pass  # not run_trial's metrics: the generic table only
    pngs = _plots(df, out.parent / "plots")
    params = [p for p in param_columns(df)]
    w = _worst(df, worst)
    replay_dir = out.parent / "replays"
    made = 0
    worst_rows = []
    for r in w.to_dict("records"):
        link = ""
        logrel = r.get("log") or ""
        if logrel and (results / logrel).is_file() and made < replays:
            target = replay_dir / f"{r['trial_id']}.html"
            if not target.is_file():
                from ..sim import Log
                from ..viz.replay import static_html

                replay_dir.mkdir(parents=True, exist_ok=True)
                static_html(Log.load(results / logrel), target, fps=10)
            made += 1
            link = os.path.relpath(target, out.parent)
        elif logrel and (results / logrel).is_file():
            link = os.path.relpath(results / logrel, out.parent)
        worst_rows.append((r, link))
    # markdown
    if readme_table:
        md += ["", "## In the README's form", "", readme_table]
    md += ["", "## Plots", ""] + [f"![{t}]({os.path.relpath(p, out.parent)})" for t, p in pngs]
    wh = ["trial", "mode", "condition", *[p[len(PARAM_PREFIX):] for p in params], "seed", "success", "final error", "replay / log", "reproduce"]
    md += ["", "## Worst trials", "", "| " + " | ".join(wh) + " |", "|" + "---|" * len(wh)]
    for r, link in worst_rows:
        cells = [r["trial_id"], r["mode"], r["condition"], *[_num(r[p]) for p in params], str(r["seed"]), _num(r.get("success")), _num(r.get("final_error"))]
        cells += [f"[{Path(link).name}]({link})" if link else "–", f"`{_command(r, params)}`"]
        md.append("| " + " | ".join(cells) + " |")
    versions = sorted(df["code_version"].dropna().unique()) if "code_version" in df else []
    md += ["", f"Code version(s): {', '.join(versions)}; task file hash(es): {', '.join(h[:12] or '–' for h in sorted(df['task_file_hash'].dropna().unique())) if 'task_file_hash' in df else '–'}."]
    out.with_suffix(".md").write_text("\n".join(md) + "\n")
    # html
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>teleassist sweep report</title><style>",
        "body{font-family:system-ui,sans-serif;margin:2em;max-width:1400px}table{border-collapse:collapse;font-size:13px}"
        "td,th{border:1px solid #ccc;padding:3px 6px;text-align:right}th{background:#f3f3f3}"
        "img{margin:4px;border:1px solid #eee}code{font-size:12px}pre{background:#f7f7f7;padding:8px;overflow-x:auto}",
        "</style></head><body>",
        f"<h1>Sweep report: {html.escape(', '.join(sorted(df['task'].unique())))}</h1>",
        f"<p>{len(df)} trials from <code>{html.escape(str(results))}</code>. Success: rate [Wilson 95 % interval]; "
        "other metrics: median [first, third quartile].</p>",
        _html_table(head, body),
    ]
    if readme_table:
        parts += ["<h2>In the README's form</h2>", f"<pre>{html.escape(readme_table)}</pre>"]
    parts.append("<h2>Plots</h2><div>")
    for title, p in pngs:
        data = base64.b64encode(p.read_bytes()).decode()
        parts.append(f"<img alt='{html.escape(title)}' title='{html.escape(title)}' src='data:image/png;base64,{data}'>")
    parts.append("</div><h2>Worst trials</h2>")
    rows_html = []
    for r, link in worst_rows:
        cells = [r["trial_id"], r["mode"], r["condition"], *[_num(r[p]) for p in params], str(r["seed"]), _num(r.get("success")), _num(r.get("final_error"))]
        tds = "".join(f"<td>{html.escape(c)}</td>" for c in cells)
        tds += f"<td><a href='{html.escape(link)}'>{html.escape(Path(link).name)}</a></td>" if link else "<td>–</td>"
        tds += f"<td style='text-align:left'><code>{html.escape(_command(r, params))}</code></td>"
        rows_html.append(f"<tr>{tds}</tr>")
    parts.append("<table><thead><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in wh) + "</tr></thead><tbody>" + "".join(rows_html) + "</tbody></table>")
    parts.append(f"<p>Code version(s): {html.escape(', '.join(versions))}.</p></body></html>")
    out.write_text("\n".join(parts))
    return out
