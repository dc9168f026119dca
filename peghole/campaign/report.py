"""A campaign's results, readable without the papers: a table of the search duration and
position error per hole per trial (failures marked "–"; its layout follows seed 000's Table 2,
hence ``table2.csv``), the success rate, the search duration per hole and trial (seed 000 Fig. 9:
one marker per trial and hole, never a line — the trials are independent), the min / mean / max
hole position error per trial (seed 000 Fig. 11), and a self-contained ``report.html`` (images
embedded) with all of it. Pure functions of the records except ``write_report``, which writes the
files. The file names keep the paper's numbers; the titles say what each shows.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import math
import statistics
from pathlib import Path

from peghole.campaign.config import CampaignConfig

DASH = "–"


def hole_names(records: list[dict]) -> list[str]:
    names: list[str] = []
    for r in records:
        for h in r.get("holes", []):
            if h["name"] not in names:
                names.append(h["name"])
    return names


def position_error(h: dict) -> float | None:
    """The seed's position error: in the hole's plane when the trial gives it, else 3D."""
    v = h.get("plane_error_mm")
    return v if v is not None else h.get("error_mm")


def _holes(r: dict) -> dict[str, dict]:
    return {h["name"]: h for h in r.get("holes", [])}


def summarize(records: list[dict]) -> dict:
    holes = [h for r in records for h in r.get("holes", [])]
    ok = [h for h in holes if h["success"]]
    errs = [e for h in ok if (e := position_error(h)) is not None]
    searches = [h["search_s"] for h in ok if h.get("search_s") is not None]
    # an insertion's true tip off the true axis at the standoff (the arm cell): what its search had to make up
    arrivals = [h["arrival_mm"] for h in holes if h.get("arrival_mm") is not None]
    compute = [r["timings_s"]["total"] for r in records if "total" in r.get("timings_s", {})]
    rss = [r["resources"]["peak_rss_mb"] for r in records if r.get("resources", {}).get("peak_rss_mb")]
    status: dict[str, int] = {}
    for r in records:
        status[r["status"]] = status.get(r["status"], 0) + 1

    def stats(v: list[float]) -> dict | None:
        return {"mean": statistics.fmean(v), "min": min(v), "max": max(v)} if v else None

    return {
        "trials": len(records),
        "status": status,
        "holes": len(holes),
        "holes_succeeded": len(ok),
        "success_rate": len(ok) / len(holes) if holes else None,
        "trials_all_holes": sum(1 for r in records if r.get("holes") and all(h["success"] for h in r["holes"])),
        "position_error_mm": stats(errs),
        "search_s": stats(searches),
        "arrival_mm": stats(arrivals),
        "compute_s": stats(compute),
        "peak_rss_mb": stats(rss),
        "code_versions": sorted({c for r in records if (c := r.get("resources", {}).get("code"))}),
    }


def table2(records: list[dict]) -> tuple[list[str], list[list[str]]]:
    """Header and rows: trial, seed, search duration per hole (when any trial has a search
    phase), position error per hole, the trial's draws, and its status. A failed hole shows "–"
    (as the seed's Table 2)."""
    names = hole_names(records)
    draw_keys = []
    for r in records:
        for k in flat_draws(r.get("draws", {})):
            if k not in draw_keys:
                draw_keys.append(k)
    search = any(h.get("search_s") is not None for r in records for h in r.get("holes", []))
    header = (["trial", "seed"] + ([f"search {n} [s]" for n in names] if search else [])
              + [f"error {n} [mm]" for n in names] + draw_keys + ["status"])
    rows = []
    for r in records:
        hs = _holes(r)
        row = [str(r["trial"]), str(r["seed"])]
        for n in names if search else []:
            h = hs.get(n)
            row.append(DASH if h is None or not h["success"] or h.get("search_s") is None else f"{h['search_s']:.3f}")
        for n in names:
            h = hs.get(n)
            e = position_error(h) if h is not None and h["success"] else None
            row.append(DASH if e is None else f"{e:.3f}")
        draws = flat_draws(r.get("draws", {}))
        for k in draw_keys:
            row.append(draw_text(draws.get(k)))
        row.append(r["status"] if r["status"] != "ok" else "ok" if all(h["success"] for h in r["holes"]) else "holes failed")
        rows.append(row)
    return header, rows


def flat_draws(draws: dict, prefix: str = "") -> dict:
    """A trial's draws with nested ones flattened into their own columns:
    ``{"hand_eye": {"source": "assumed", "error_mm": 1.0}}`` -> ``{"hand_eye source": "assumed",
    "hand_eye error_mm": 1.0}`` (a table cell never shows a dict)."""
    out = {}
    for k, v in draws.items():
        if isinstance(v, dict):
            out.update(flat_draws(v, f"{prefix}{k} "))
        else:
            out[f"{prefix}{k}"] = v
    return out


def draw_text(v) -> str:
    """One draw as a table cell: numbers with %g, lists space-separated, nothing for None."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return " ".join(draw_text(x) for x in v)
    return str(v)


def failures(records: list[dict]) -> list[tuple[int, str, str]]:
    """(trial, hole or "", reason) for every failed trial and failed hole."""
    out = []
    for r in records:
        if r["status"] != "ok":
            out.append((r["trial"], "", f"{r['status']}: {r['failure_reason']}"))
            continue
        for h in r.get("holes", []):
            if not h["success"]:
                out.append((r["trial"], h["name"], h.get("failure_reason") or "failed"))
    return out


def by_condition(records: list[dict]) -> list[list[str]]:
    """Per value of each text draw (e.g. light): trials, hole success rate, mean position error."""
    keys = []
    for r in records:
        for k, v in r.get("draws", {}).items():
            if isinstance(v, str) and k not in keys:
                keys.append(k)
    rows = []
    for k in keys:
        values = sorted({r["draws"][k] for r in records if isinstance(r.get("draws", {}).get(k), str)})
        for v in values:
            sel = [r for r in records if r.get("draws", {}).get(k) == v]
            s = summarize(sel)
            e = s["position_error_mm"]
            rows.append([f"{k} = {v}", str(len(sel)),
                         DASH if s["success_rate"] is None else f"{100 * s['success_rate']:.1f} %",
                         DASH if e is None else f"{e['mean']:.2f}"])
    return rows


# --- figures (matplotlib's Agg canvas, no pyplot state) ---

def _figure(width: float = 8.0, height: float = 3.6):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _trial_axis(ax) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trial")


def fig_search_duration(records: list[dict]) -> bytes | None:
    """Search duration per hole per trial (seed 000 Fig. 9): one marker per trial and hole, the
    holes side by side at each trial (independent trials: no line joins them); None when no trial
    has a search phase."""
    names = hole_names(records)
    series = {n: [(r["trial"], h["search_s"]) for r in records if (h := _holes(r).get(n)) and h["success"]
                  and h.get("search_s") is not None] for n in names}
    if not any(series.values()):
        return None
    fig = _figure()
    ax = fig.add_subplot()
    trials = [r["trial"] for r in records]
    ax.set_xlim(min(trials) - 0.6, max(trials) + 0.6)
    width = 0.6 / max(len(names), 1)
    markers = "osD^v<>ph*"
    for i, (n, pts) in enumerate(series.items()):
        if pts:
            dx = (i - 0.5 * (len(names) - 1)) * width
            ax.plot([p[0] + dx for p in pts], [p[1] for p in pts], markers[i % len(markers)], ms=5, ls="none",
                    label=n)
    _trial_axis(ax)
    ax.set_ylabel("search duration [s]")
    ax.set_ylim(bottom=0.0)
    ax.set_title("Search phase duration per hole and trial")
    ax.grid(alpha=0.3)
    ax.legend(title="hole", loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8)  # beside, never on a marker
    return _png(fig)


def fig_position_error(records: list[dict]) -> bytes | None:
    """Hole position error per trial (seed 000 Fig. 11): per trial, a grey box from the minimum to the mean hole error and an orange box
    from the mean to the maximum (over the trial's holes with an error); None when there is none."""
    xs, lo, mid, hi = [], [], [], []
    for r in records:
        e = [v for h in r.get("holes", []) if h["success"] and (v := position_error(h)) is not None]
        if e:
            xs.append(r["trial"])
            lo.append(min(e))
            mid.append(statistics.fmean(e))
            hi.append(max(e))
    if not xs:
        return None
    fig = _figure()
    ax = fig.add_subplot()
    trials = [r["trial"] for r in records]
    ax.set_xlim(min(trials) - 0.6, max(trials) + 0.6)  # failed trials stay visible as gaps
    ax.bar(xs, [m - a for a, m in zip(lo, mid)], bottom=lo, width=0.6, color="0.6", label="min to mean")
    ax.bar(xs, [b - m for m, b in zip(mid, hi)], bottom=mid, width=0.6, color="tab:orange", label="mean to max")
    ax.plot(xs, mid, "_", color="k", ms=18, mew=1.5, ls="none", label="mean")  # seen where min = mean = max
    _trial_axis(ax)
    ax.set_ylim(bottom=0.0)
    ax.set_ylabel("hole position error [mm]")
    ax.set_title("Error between the localized and the actual hole positions")
    ax.grid(alpha=0.3, axis="y")
    ax.legend()
    return _png(fig)


# --- files ---

def _fmt(v: float | None, unit: str = "", digits: int = 2) -> str:
    return DASH if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}{unit}"


def _html_table(header: list[str], rows: list[list[str]], table_id: str, classes: list[str] | None = None) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = []
    for i, row in enumerate(rows):
        cls = f' class="{classes[i]}"' if classes and classes[i] else ""
        body.append(f"<tr{cls}>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>")
    return f'<table id="{table_id}"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>'


def write_report(out: str | Path, cfg: CampaignConfig, records: list[dict]) -> Path:
    """Write ``table2.csv``, ``fig9_search_duration.png``, ``fig11_position_error.png`` (when
    there is data for them) and ``report.html`` into ``out``; returns the report's path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    header, rows = table2(records)
    with open(out / "table2.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows([["" if c == DASH else c for c in row] for row in rows])
    s = summarize(records)
    figs = {}
    for name, title, png in (("fig9_search_duration", "Search duration per hole and trial", fig_search_duration(records)),
                             ("fig11_position_error", "Hole position error per trial: grey from the smallest to the mean "
                                                      "hole error, orange from the mean to the largest",
                              fig_position_error(records))):
        path = out / f"{name}.png"
        if png is None:
            path.unlink(missing_ok=True)
            figs[name] = (title, None)
        else:
            path.write_bytes(png)
            figs[name] = (title, png)

    rate = s["success_rate"]
    err, srch, comp, rss = s["position_error_mm"], s["search_s"], s["compute_s"], s["peak_rss_mb"]
    summary_rows = [
        ["trial kind", cfg.kind],
        ["trials", f"{s['trials']} of {cfg.trials} (" + ", ".join(f"{v} {k}" for k, v in sorted(s["status"].items())) + ")"],
        ["success rate (holes)", f"{DASH if rate is None else f'{100 * rate:.1f} %'} ({s['holes_succeeded']} of {s['holes']} holes)"],
        ["trials with every hole done", f"{s['trials_all_holes']} of {s['trials']}"],
        ["position error [mm] mean / min / max", DASH if err is None else f"{err['mean']:.2f} / {err['min']:.2f} / {err['max']:.2f}"],
        ["search duration [s] mean / min / max", DASH if srch is None else f"{srch['mean']:.2f} / {srch['min']:.2f} / {srch['max']:.2f}"],
        *([["true tip off the true hole axis at the standoff [mm] mean / min / max",
            f"{arr['mean']:.2f} / {arr['min']:.2f} / {arr['max']:.2f}"]] if (arr := s.get("arrival_mm")) else []),
        ["compute per trial [s] mean / max", DASH if comp is None else f"{comp['mean']:.2f} / {comp['max']:.2f}"],
        ["peak resident memory per trial [MiB] max", DASH if rss is None else f"{rss['max']:.0f}"],
        ["seeds", f"{cfg.seed} … {cfg.seed + cfg.trials - 1} (trial i runs with seed {cfg.seed} + i)"],
        ["peghole code", ", ".join(s["code_versions"]) + (" — WARNING: the trials ran with different code"
                                                          if len(s["code_versions"]) > 1 else "")],
    ]
    cond_rows = by_condition(records)
    fig_search = figs["fig9_search_duration"][1] is not None
    classes = ["failed" if r[-1] != "ok" else "" for r in rows]
    fail_rows = [[str(t), h or "(trial)", reason] for t, h, reason in failures(records)]
    res_rows = [[str(r["trial"]), _fmt(r.get("resources", {}).get("wall_s"), " s"),
                 _fmt(r.get("timings_s", {}).get("total"), " s"),
                 _fmt(r.get("resources", {}).get("peak_rss_mb"), "", 0), str(r.get("resources", {}).get("backend", ""))]
                for r in records]
    fig_html = []
    for name, (title, png) in figs.items():
        if png is None:
            fig_html.append(f'<h2>{html.escape(title)}</h2><p class="note" id="{name}-none">No data: no successful hole '
                            f'{"has a search phase in this trial kind" if "fig9" in name else "has a position error"}.</p>')
        else:
            b64 = base64.b64encode(png).decode()
            fig_html.append(f'<h2>{html.escape(title)}</h2><figure><img id="{name}" alt="{html.escape(title)}" '
                            f'src="data:image/png;base64,{b64}"><figcaption>also <a href="{name}.png">{name}.png</a>'
                            f'</figcaption></figure>')
    err_kind = ("in the plane of the hole neighbourhood" if any(h.get("plane_error_mm") is not None
                                                              for r in records for h in r.get("holes", [])) else "3D")
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>peghole campaign report</title>
<style>
body {{ font-family: sans-serif; margin: 2em; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; font-size: 0.9em; }}
th, td {{ border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }}
th {{ background: #eee; }}
td:first-child, th:first-child, #failures td, #summary td {{ text-align: left; }}
tr.failed td {{ background: #fde8e8; }}
img {{ max-width: 100%; }}
.note {{ color: #666; }}
.ref {{ color: #888; font-size: 0.75em; margin-top: 2em; }}
</style></head><body>
<h1>peghole campaign: {html.escape(cfg.kind)}, {s['trials']} trials</h1>
<h2>Summary</h2>
{_html_table(["quantity", "value"], summary_rows, "summary")}
{_html_table(["condition", "trials", "success rate", "mean error [mm]"], cond_rows, "conditions") if cond_rows else ""}
<h2>Search duration and position error per hole per trial</h2>
<p class="note">Position error {err_kind}. "{DASH}": the hole failed (see the failures below){"" if fig_search else "; no hole has a search duration, so the table has no search columns"}.</p>
{_html_table(header, rows, "table2", classes)}
{"".join(fig_html)}
<h2>Failures</h2>
{_html_table(["trial", "hole", "reason"], fail_rows, "failures") if fail_rows else '<p id="failures-none">None.</p>'}
<h2>Resources</h2>
{_html_table(["trial", "wall time", "compute", "peak RSS [MiB]", "backend"], res_rows, "resources")}
<p class="note">Data: trials.jsonl (one record per trial), campaign.yaml (the config), table2.csv (the table above).</p>
<p class="ref" id="reference">The table and the two figures follow the evaluation of the seed paper on
vision-guided peg-in-hole assembly with a momentum observer and admittance control (its Table 2, Fig. 9 and Fig. 11).</p>
</body></html>
"""
    path = out / "report.html"
    path.write_text(doc, encoding="utf-8")
    return path
