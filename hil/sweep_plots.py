"""summary.png of a sweep: Euro NCAP impact-speed heat maps, or the robustness noise-cell heat map.

Where this sits: called by :func:`hil.sweep.run_sweep` with the summary dict (rows + totals).

Colours, the same in both plots: a cell that passed (avoided; no false activation) is green with
its text ("ok", "30/30") in black; a failure is drawn from a yellow -> orange -> dark red scale
that never comes near green, with white text where the cell is dark; a cell with no run is light
grey with "-". Text colour is chosen from the cell's luminance, so every label stays readable.
"""
from __future__ import annotations

import math
from pathlib import Path

__all__ = ["OK_COLOUR", "write_robustness_plot", "write_summary_plot"]

OK_COLOUR = "#74c476"  # passed
NONE_COLOUR = "#e6e6e6"  # no run in this cell


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _bad_cmap():
    """Yellow -> dark red, without the near-white start of YlOrRd (kept apart from "ok")."""
    from matplotlib.colors import LinearSegmentedColormap
    import matplotlib

    base = matplotlib.colormaps["YlOrRd"]
    return LinearSegmentedColormap.from_list("bad", [base(x) for x in
                                                     (0.25, 0.45, 0.65, 0.85, 1.0)])


def _luminance(rgb) -> float:
    """WCAG relative luminance of an sRGB colour (components 0..1)."""
    lin = [c / 12.92 if c <= 0.03928 else ((c + 0.055) / 1.055) ** 2.4 for c in rgb[:3]]
    return 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]


def _text_colour(rgba) -> str:
    """Black or white, whichever contrasts more with the cell (WCAG contrast ratio)."""
    lum = _luminance(rgba)
    return "black" if (lum + 0.05) / 0.05 >= 1.05 / (lum + 0.05) else "white"


def _cells(ax, values, labels, passed, vmax: float, cmap) -> None:
    """Draw a matrix of cells: passed -> OK_COLOUR, NaN -> grey, else cmap(value / vmax)."""
    import numpy as np
    from matplotlib.colors import to_rgba

    n_i, n_j = len(values), len(values[0]) if values else 0
    rgb = np.zeros((n_i, n_j, 4))
    for i in range(n_i):
        for j in range(n_j):
            v = values[i][j]
            if passed[i][j]:
                c = to_rgba(OK_COLOUR)
            elif v is None or (isinstance(v, float) and math.isnan(v)):
                c = to_rgba(NONE_COLOUR)
            else:
                c = cmap(min(1.0, max(0.0, v / vmax)))
            rgb[i, j] = c
            ax.text(j, i, labels[i][j], ha="center", va="center", fontsize=7,
                    color=_text_colour(c))
    ax.imshow(rgb, aspect="auto", interpolation="nearest")


def _impact_grid(rows, family, overlaps, cols, colkey, vmax):
    """(values, labels, passed): "ok" avoided, the impact speed, "?" undecided, "err" error."""
    vals = [[math.nan] * len(cols) for _ in overlaps]
    labels = [["-"] * len(cols) for _ in overlaps]
    passed = [[False] * len(cols) for _ in overlaps]
    for r in rows:
        if r["family"] != family:
            continue
        try:
            i, j = overlaps.index(r["overlap_pct"]), cols.index(colkey(r))
        except ValueError:
            continue
        if r.get("outcome") == "error" or r.get("collision") is None:
            vals[i][j], labels[i][j] = vmax, "err"
        elif r["collision"]:
            v = float(r.get("impact_speed_kmh") or 0.0)
            vals[i][j], labels[i][j] = v, f"{v:.0f}" if v >= 0.5 else f"{v:.1f}"
        elif r.get("outcome") == "undecided":
            vals[i][j], labels[i][j] = 0.3 * vmax, "?"
        else:
            vals[i][j], labels[i][j], passed[i][j] = 0.0, "ok", True
    return vals, labels, passed


def write_summary_plot(path: Path, summary: dict) -> None:
    """Euro NCAP: relative impact speed per test and overlap (ok = avoided); false-activation table."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    from hil.scenarios import OVERLAPS_PCT

    plt = _plt()
    rows = summary["runs"]
    ov = list(OVERLAPS_PCT)
    ccrs_cols = list(range(10, 55, 5))
    ccrm_cols = list(range(30, 85, 5))
    ccrb_cols = [(12.0, 2.0), (12.0, 6.0), (40.0, 2.0), (40.0, 6.0)]
    vmax = max(10.0, max(((r.get("impact_speed_kmh") or 0.0) for r in rows
                          if r.get("collision")), default=0.0))
    speed = lambda r: int(r["ego_speed_kmh"])  # noqa: E731
    panels = [
        ("CCRs: ego km/h", ccrs_cols, _impact_grid(rows, "CCRs", ov, ccrs_cols, speed, vmax),
         [str(c) for c in ccrs_cols]),
        ("CCRm: ego km/h (target 20)", ccrm_cols, _impact_grid(rows, "CCRm", ov, ccrm_cols, speed, vmax),
         [str(c) for c in ccrm_cols]),
        ("CCRb: gap / target decel", ccrb_cols,
         _impact_grid(rows, "CCRb", ov, ccrb_cols,
                      lambda r: (r["gap_m"], -r["target_accel_mps2"]), vmax),
         [f"{g:.0f} m\n{d:.0f} m/s²" for g, d in ccrb_cols]),
    ]
    fig = plt.figure(figsize=(15, 9))
    gs = fig.add_gridspec(2, 3, width_ratios=[1.0, 1.2, 0.04], hspace=0.4, wspace=0.25)
    cmap = _bad_cmap()
    for slot, (title, cols, (vals, labels, passed), ticks) in zip(
            [gs[0, 0], gs[0, 1], gs[1, 0]], panels):
        ax = fig.add_subplot(slot)
        _cells(ax, vals, labels, passed, vmax, cmap)
        ax.set_xticks(range(len(cols)), ticks, fontsize=7)
        ax.set_yticks(range(len(ov)), [f"{o:g} %" for o in ov], fontsize=8)
        ax.set_ylabel("overlap", fontsize=8)
        ax.set_title(title + "\nrelative impact speed km/h (ok = avoided, ? = undecided, - = not run)",
                     fontsize=9)
    fig.colorbar(ScalarMappable(Normalize(0, vmax), cmap), cax=fig.add_subplot(gs[:, 2]),
                 label="relative impact speed at contact (km/h)")
    _fa_table(fig.add_subplot(gs[1, 1]), [r for r in rows if r["family"] == "false-activation"])
    t = summary["totals"]
    head = "Night sweep" if summary.get("suite") == "night" else "Euro NCAP sweep"
    if summary.get("interrupted"):
        head += f" (INTERRUPTED: {summary.get('finished_runs')}/{summary.get('planned_runs')} runs)"
    fig.suptitle(f"{head}, scorer {summary['scorer']}, sensor {summary['sensor']}: "
                 f"{t['avoided']}/{t['scored_tests']} avoided, {t['collisions']} collisions, "
                 f"{t['false_activations']}/{t['false_activation_cases']} false activations, "
                 f"points {t['points']:.1f}/{t['max_points']:.0f} ({t['points_pct']} %)")
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _fa_table(ax, fa: list[dict]) -> None:
    ax.axis("off")
    ax.set_title("false-activation cases (no PARTIAL/FULL request allowed)", fontsize=9)
    if not fa:
        ax.text(0.5, 0.5, "none run", ha="center", va="center", fontsize=9)
        return
    cells = [[r["scenario"], r.get("outcome") or "", "YES" if r.get("false_activation") else "no",
              "-" if r.get("first_warning_ttc_s") is None else f"{r['first_warning_ttc_s']:.2f}"]
             for r in fa]
    tab = ax.table(cellText=cells, colLabels=["case", "outcome", "brake\nrequest",
                                              "first warning\nTTC (s)"],
                   loc="center", cellLoc="left", colWidths=[0.40, 0.30, 0.12, 0.18])
    tab.auto_set_font_size(False)
    tab.set_fontsize(8)
    tab.scale(1, 1.6)
    for j in range(4):
        tab[0, j].set_height(tab[0, j].get_height() * 1.6)  # two-line headers
        tab[0, j].set_facecolor("#dddddd")
    for i, r in enumerate(fa, start=1):
        tab[i, 2].set_facecolor("#f4a6a6" if r.get("false_activation") else OK_COLOUR)


def write_robustness_plot(path: Path, summary: dict) -> None:
    """Per noise cell (box jitter x dropouts, one panel per extra latency; seeds pooled): avoided
    AEB tests (top row) and false activations (bottom row), as counts of the cell's runs."""
    plt = _plt()
    cells = summary.get("noise_cells") or []
    jit = sorted({c["jitter_pct"] for c in cells})
    drop = sorted({c["dropout_pct"] for c in cells})
    lats = sorted({c["latency_ms"] for c in cells})
    at = {(c["jitter_pct"], c["dropout_pct"], c["latency_ms"]): c for c in cells}
    cmap = _bad_cmap()
    fig, axes = plt.subplots(2, max(1, len(lats)), figsize=(3.4 * max(1, len(lats)) + 1, 7.2),
                             squeeze=False)
    for k, lat in enumerate(lats):
        for row, what in enumerate(("avoided", "false")):
            ax = axes[row][k]
            vals, labels, passed = [], [], []
            for j in jit:
                v_line, l_line, p_line = [], [], []
                for d in drop:
                    c = at.get((j, d, lat))
                    if what == "avoided":
                        n, good = (c["scored_tests"], c["avoided"]) if c else (0, 0)
                        bad = n - good
                        l_line.append(f"{good}/{n}" if n else "-")
                    else:
                        n, bad = (c["false_activation_cases"], c["false_activations"]) if c \
                            else (0, 0)
                        l_line.append(f"{bad}/{n}" if n else "-")
                    p_line.append(bool(n) and bad == 0)
                    v_line.append(bad / n if n else math.nan)
                vals.append(v_line)
                labels.append(l_line)
                passed.append(p_line)
            _cells(ax, vals, labels, passed, 1.0, cmap)
            ax.set_xticks(range(len(drop)), [f"{d:g} %" for d in drop], fontsize=8)
            ax.set_yticks(range(len(jit)), [f"{j:g} %" for j in jit], fontsize=8)
            ax.set_xlabel("detection dropouts", fontsize=8)
            if k == 0:
                ax.set_ylabel("box jitter (1 sigma)", fontsize=8)
            ax.set_title(f"+{lat:g} ms latency: " + ("AEB tests avoided" if what == "avoided"
                                                      else "false activations"), fontsize=9)
    t = summary["totals"]
    head = f"{summary['suite']} sweep" + (
        f" (INTERRUPTED: {summary.get('finished_runs')}/{summary.get('planned_runs')} runs)"
        if summary.get("interrupted") else "")
    fig.suptitle(f"{head}, scorer {summary['scorer']}, sensor {summary['sensor']}: "
                 f"{t['avoided']}/{t['scored_tests']} AEB runs avoided, "
                 f"{t['false_activations']}/{t['false_activation_cases']} false activations\n"
                 f"per noise cell, seeds pooled (green: every run passed; yellow to dark red: the "
                 f"share that failed)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.savefig(path, dpi=80)
    plt.close(fig)
