"""Training dashboard: one self-contained HTML file (inline SVG, no scripts, opens offline) from stage 01's
rows.

``write_dashboard(path, rows, title, eta_s)`` renders the per-iteration dicts of ``metrics.jsonl`` as one
small panel per curve group (``panels``): return, episode length, terrain level (teacher / student envs, per
terrain type), velocity tracking, air time, action std, learning rate, KL, student share, env steps/s, plus
the curriculum, episode distance and reward per step; a header gives the latest iteration, env steps, wall
time and ETA. Missing, ``None`` or non-finite values are skipped (a curve joins the points it has); a panel
with no value at all says "no data yet". The file is written atomically (``gaphl.core.fileio``), so a browser
(which the page asks to reload every ``auto_reload_s``) never sees half a file. Series longer than
``max_points`` are thinned to evenly spaced rows (the newest always kept).
"""

from __future__ import annotations

import dataclasses
import html
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from gaphl.core.fileio import write_text_atomic

_TERRAIN_GROUPS = ("terrain_level/teacher", "terrain_level/student", "terrain_level/all")
"""``terrain_level/*`` keys that are not a terrain type; every other ``terrain_level/<type>`` key is one."""
COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")

# plot geometry (SVG user units = CSS px)
_W, _H = 380, 180
_LEFT, _RIGHT, _TOP, _BOTTOM = 56, 10, 8, 22


@dataclasses.dataclass(frozen=True)
class Series:
    key: str
    """Row key (``metrics.jsonl``)."""
    label: str
    """Legend text."""
    scale: float = 1.0
    """Multiplies the value (a per-step reward -> per second: ``1 / ctrl_dt_s``)."""


@dataclasses.dataclass(frozen=True)
class Panel:
    title: str
    """Panel heading (unique)."""
    unit: str
    """Y-axis quantity and unit, shown under the heading."""
    series: tuple[Series, ...]
    log_y: bool = False
    """Log10 y axis (only positive values are drawn)."""


def terrain_type_keys(rows: Sequence[dict]) -> list[str]:
    """The ``terrain_level/<type>`` keys present in any row, first seen first (the env's
    types, whatever they are)."""
    seen: set[str] = set()
    keys: list[str] = []
    for r in rows:
        if not r.keys() <= seen:
            new = r.keys() - seen
            seen |= new
            keys += [k for k in r if k in new and k.startswith("terrain_level/") and k not in _TERRAIN_GROUPS]
    return keys


def panels(rows: Sequence[dict] = (), ctrl_dt_s: float = 0.02) -> tuple[Panel, ...]:
    """The dashboard's panels, in page order. ``rows`` name the terrain types (``terrain_type_keys``);
    ``ctrl_dt_s`` turns the per-step tracking reward into reward per second."""
    return (
        Panel("Episode return", "undiscounted return of completed episodes",
              (Series("episode_return", "return"),)),
        Panel("Episode length", "control steps of completed episodes", (Series("episode_length", "length"),)),
        Panel("Terrain level", "mean level (0-9)", (Series("terrain_level/teacher", "teacher envs"),
                                                    Series("terrain_level/student", "student envs"))),
        Panel("Terrain level per type", "mean level of teacher envs (0-9)",
              tuple(Series(k, k.removeprefix("terrain_level/")) for k in terrain_type_keys(rows))),
        Panel("Velocity tracking", "reward per second; probe in [0, 1]",
              (Series("reward/tracking_lin_vel", "reward/tracking_lin_vel per s", 1.0 / ctrl_dt_s),
               Series("probe/tracking_lin_vel", "probe/tracking_lin_vel (raw)"))),
        Panel("Air time", "s per touchdown", (Series("probe/air_time_s", "air time"),)),
        Panel("Action std", "mean policy std", (Series("action_std", "action std"),)),
        Panel("Learning rate", "log scale", (Series("learning_rate", "learning rate"),), log_y=True),
        Panel("KL", "mean KL (log scale)", (Series("kl", "kl"),), log_y=True),
        Panel("Student share", "fraction of envs acting with the student",
              (Series("student_ratio", "student share"),)),
        Panel("Env steps/s", "training throughput (log rows)", (Series("env_steps_per_s", "env steps/s"),)),
        Panel("Curriculum", "progress and penalty scale in [0, 1]",
              (Series("curriculum_progress", "curriculum progress"),
               Series("penalty_scale", "penalty scale"))),
        Panel("Episode distance", "m walked per completed episode",
              (Series("probe/episode_distance_m", "distance"),)),
        Panel("Reward per step", "unclipped, all terms",
              (Series("probe/reward_unclipped", "reward per step"),)),
    )


def _number(v) -> float | None:
    """A finite float, or None for missing / None / NaN / inf / non-numbers."""
    if not isinstance(v, (int, float)):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _column(rows: Sequence[dict], key: str) -> np.ndarray:
    """float64 values of ``key`` per row; NaN where missing, None, non-finite or not a
    number (bools: 0 / 1)."""
    values = [r.get(key) for r in rows]
    try:
        col = np.array(values, dtype=np.float64)  # None -> NaN
    except (TypeError, ValueError):  # a string or other odd value somewhere: the slow, forgiving path
        col = np.array([np.nan if (v := _number(x)) is None else v for x in values], dtype=np.float64)
    if col.dtype.kind != "f" or col.shape != (len(rows),):
        return np.full(len(rows), np.nan)
    col[~np.isfinite(col)] = np.nan
    return col


def _iterations(rows: Sequence[dict]) -> np.ndarray:
    x = _column(rows, "iteration")
    return np.where(np.isnan(x), np.arange(len(rows), dtype=np.float64), x)  # no iteration: the row index


def series_points(rows: Sequence[dict], s: Series, log_y: bool = False, max_points: int = 2000,
                  iterations: np.ndarray | None = None) -> list[tuple[float, float]]:
    """(iteration, value * scale) of the rows that have a finite value (positive on a log axis), thinned to at
    most ``max_points`` evenly spaced ones (the last kept). ``iterations``: the rows' x values, if at hand."""
    y = _column(rows, s.key) * s.scale
    x = _iterations(rows) if iterations is None else iterations
    keep = np.flatnonzero(~np.isnan(y) & ((y > 0) if log_y else True))
    if len(keep) > max_points >= 2:
        keep = keep[np.round(np.linspace(0, len(keep) - 1, max_points)).astype(int)]
    return list(zip(x[keep].tolist(), y[keep].tolist(), strict=True))


def _fmt(v: float) -> str:
    """Short number: 3 significant digits, k / M suffixes from a thousand up to a billion."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if scale <= abs(v) < 1e3 * scale:
            return f"{v / scale:.3g}{suffix}"
    return f"{v:.3g}" if v != 0 else "0"


def format_eta(eta_s: float | None) -> str:
    """'12.3 min' (or '2 h 05 min' from 100 minutes on); '-' when unknown (None, NaN, negative)."""
    eta = _number(eta_s)
    if eta is None or eta < 0:
        return "-"
    minutes = eta / 60
    if minutes < 100:
        return f"{minutes:.1f} min"
    hours, rest = divmod(round(minutes), 60)
    return f"{hours} h {rest:02d} min"


def _ticks(lo: float, hi: float, log_y: bool) -> list[float]:
    """Tick positions (axis units: log10 of the value on a log axis) at round values inside [lo, hi]."""
    if log_y and math.floor(hi) - math.ceil(lo) >= 1:  # at least two decades: powers of ten
        exps = range(math.ceil(lo), math.floor(hi) + 1)
        stride = max(1, math.ceil(len(exps) / 5))
        return [float(e) for e in exps[::stride]]
    if log_y:
        return [lo + (hi - lo) * f for f in (0.1, 0.5, 0.9)]
    raw = (hi - lo) / 4
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    return [k * step for k in range(math.ceil(lo / step), math.floor(hi / step) + 1)]


def _axis(lo: float, hi: float) -> tuple[float, float]:
    if hi > lo:
        pad = 0.05 * (hi - lo)
        return lo - pad, hi + pad
    pad = abs(lo) * 0.1 or 1.0
    return lo - pad, hi + pad


def _panel_svg(panel: Panel, curves: list[tuple[Series, str, list[tuple[float, float]]]]) -> str:
    """Inline SVG of one panel's curves (at least one curve non-empty)."""
    tf: Callable[[float], float] = math.log10 if panel.log_y else (lambda v: v)
    xs = [x for _, _, p in curves for x, _ in p]
    ys = [tf(y) for _, _, p in curves for _, y in p]
    x0, x1 = (min(xs), max(xs)) if max(xs) > min(xs) else (min(xs) - 1, max(xs) + 1)
    y0, y1 = _axis(min(ys), max(ys))
    pw, ph = _W - _LEFT - _RIGHT, _H - _TOP - _BOTTOM
    sx = lambda x: _LEFT + (x - x0) / (x1 - x0) * pw
    sy = lambda y: _TOP + (y1 - y) / (y1 - y0) * ph
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{_W}" height="{_H}" viewBox="0 0 {_W} {_H}" '
           f'role="img" aria-label="{html.escape(panel.title)}">',
           f'<rect x="{_LEFT}" y="{_TOP}" width="{pw}" height="{ph}" fill="#fff" stroke="#bbb"/>']
    for yv in _ticks(y0, y1, panel.log_y):  # horizontal grid lines with value labels
        label = _fmt(10**yv if panel.log_y else yv)
        out.append(f'<line x1="{_LEFT}" x2="{_LEFT + pw}" y1="{sy(yv):.1f}" y2="{sy(yv):.1f}" stroke="#eee"/>'
                   f'<text x="{_LEFT - 4}" y="{sy(yv) + 3:.1f}" '
                   f'text-anchor="end">{html.escape(label)}</text>')
    for xv, anchor in ((x0, "start"), (x1, "end")):
        out.append(f'<text x="{sx(xv):.1f}" y="{_H - 6}" '
                   f'text-anchor="{anchor}">{html.escape(_fmt(xv))}</text>')
    out.append(f'<text x="{_LEFT + pw / 2:.1f}" y="{_H - 6}" text-anchor="middle" '
               'fill="#888">iteration</text>')
    for s, color, pts in curves:
        if not pts:
            continue
        coords = " ".join(f"{sx(x):.1f},{sy(tf(y)):.1f}" for x, y in pts)
        key = html.escape(s.key)
        out.append(f'<polyline data-series="{key}" fill="none" stroke="{color}" stroke-width="1.5" '
                   f'points="{coords}"/>')
        lx, ly = pts[-1]
        out.append(f'<circle data-series="{key}" cx="{sx(lx):.1f}" cy="{sy(tf(ly)):.1f}" r="2.5" '
                   f'fill="{color}"/>')
    out.append("</svg>")
    return "".join(out)


def _panel_html(panel: Panel, rows: Sequence[dict], max_points: int, iterations: np.ndarray) -> str:
    curves = [(s, COLORS[i % len(COLORS)], series_points(rows, s, panel.log_y, max_points, iterations))
              for i, s in enumerate(panel.series)]
    head = (f'<section class="panel"><h2>{html.escape(panel.title)}</h2>'
            f'<div class="unit">{html.escape(panel.unit)}</div>')
    if not any(p for _, _, p in curves):
        return head + '<div class="empty">no data yet</div></section>'
    legend = []
    for s, color, pts in curves:
        latest = f"{_fmt(pts[-1][1])} (it {_fmt(pts[-1][0])})" if pts else "no data yet"
        legend.append(f'<li><span class="swatch" style="background:{color}"></span>{html.escape(s.label)}: '
                      f'{html.escape(latest)}</li>')
    return head + _panel_svg(panel, curves) + f'<ul class="legend">{"".join(legend)}</ul></section>'


_STYLE = """
body { font: 13px system-ui, sans-serif; margin: 16px; color: #222; background: #f6f6f6; }
h1 { font-size: 17px; margin: 0 0 4px; } .header { margin-bottom: 12px; color: #444; }
.grid { display: flex; flex-wrap: wrap; gap: 12px; }
.panel { background: #fff; border: 1px solid #ddd; border-radius: 4px; padding: 8px; width: 380px; }
h2 { font-size: 14px; margin: 0; } .unit { color: #777; font-size: 11px; margin-bottom: 4px; }
svg text { font-size: 10px; fill: #555; }
.legend { list-style: none; padding: 0; margin: 4px 0 0; font-size: 11px; }
.swatch { display: inline-block; width: 10px; height: 10px; margin-right: 4px; vertical-align: -1px; }
.empty { height: 180px; display: flex; align-items: center; justify-content: center; color: #999;
         border: 1px dashed #ccc; }
"""


def render_dashboard(rows: Sequence[dict], title: str, eta_s: float | None = None,
                     panels_: Sequence[Panel] | None = None, max_points: int = 2000,
                     auto_reload_s: int | None = 30
                     ) -> str:
    """The dashboard page as an HTML string (see ``write_dashboard``); ``panels_``
    default: ``panels(rows)``."""
    panels_ = panels(rows) if panels_ is None else panels_
    last = rows[-1] if rows else {}
    it, steps, wall = (_number(last.get(k)) for k in ("iteration", "env_steps", "wall_s"))
    header = (f"iteration {int(it) if it is not None else '-'} | "
              f"env steps {f'{int(steps):,}' if steps is not None else '-'} | "
              f"wall {f'{wall / 60:.1f} min' if wall is not None else '-'} | ETA {format_eta(eta_s)}")
    reload = f'<meta http-equiv="refresh" content="{int(auto_reload_s)}">' if auto_reload_s else ""
    iterations = _iterations(rows)
    body = "".join(_panel_html(p, rows, max_points, iterations) for p in panels_)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">{reload}'
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>"
            f'<h1>{html.escape(title)}</h1><div class="header">{html.escape(header)}</div>'
            f'<div class="grid">{body}</div></body></html>\n')


def write_dashboard(path: Path, rows: list[dict], title: str, eta_s: float | None = None, *,
                    ctrl_dt_s: float = 0.02, max_points: int = 2000, auto_reload_s: int | None = 30) -> Path:
    """Write the dashboard of ``rows`` (stage 01's per-iteration metric dicts, oldest first) to ``path``
    atomically (``gaphl.core.fileio.write_text_atomic``); returns ``path``.

    ``eta_s``: seconds left (None or NaN: shown as '-'). ``ctrl_dt_s``: the env's control step, which turns
    the per-step ``reward/tracking_lin_vel`` into reward per second. ``auto_reload_s``: the page reloads
    itself this often in a browser (None: never).
    """
    text = render_dashboard(rows, title, eta_s, panels(rows, ctrl_dt_s), max_points, auto_reload_s)
    return write_text_atomic(path, text)
