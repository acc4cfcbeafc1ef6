"""Training dashboard: every panel is on the page, each series is one polyline of its finite values, empty
panels say so, text is escaped, the file is replaced atomically."""

import math
import re

from gaphl.rl import dashboard

TITLES = ("Episode return", "Episode length", "Terrain level", "Terrain level per type", "Velocity tracking",
          "Air time", "Action std", "Learning rate", "KL", "Student share", "Env steps/s")


def _rows() -> list[dict]:
    """Five iterations as stage 01 logs them: NaN/None gaps, steps/s only on log rows, one all-None key."""
    nan = float("nan")
    rows = []
    for it in range(1, 6):
        rows.append({
            "iteration": it, "env_steps": it * 1000, "wall_s": 60.0 * it,
            "episode_return": None if it == 1 else 2.0 * it,  # 4 values
            "episode_length": [None, nan, 30.0, 40.0, 50.0][it - 1],  # 3 values
            "terrain_level/teacher": 0.1 * it, "terrain_level/student": None if it < 4 else 0.5,  # 5, 2
            "terrain_level/flat": 1.0 * it, "terrain_level/gaps": None,  # 5, 0
            "reward/tracking_lin_vel": 0.01, "probe/tracking_lin_vel": 0.5,
            "probe/air_time_s": None,  # the all-None panel
            "action_std": 1.0 - 0.1 * it, "learning_rate": 1e-3 / it,
            "kl": [0.02, 0.0, 0.01, 0.01, 0.005][it - 1],
            "student_ratio": 0.1 * (it - 1), "curriculum_progress": 0.2 * it, "penalty_scale": 0.1,
            "probe/episode_distance_m": None, "probe/reward_unclipped": 0.02,
        })
        if it % 2 == 0:
            rows[-1]["env_steps_per_s"] = 5000.0 + it  # 2 values
    return rows


def _panels(text: str) -> dict[str, str]:
    """Panel title -> its HTML."""
    return {m[1]: m[0] for m in re.finditer(r'<section class="panel"><h2>(.*?)</h2>.*?</section>', text,
                                            re.S)}


def _polyline_points(panel_html: str) -> dict[str, int]:
    """Series key -> number of points of its polyline."""
    return {m[1]: len(m[2].split())
            for m in re.finditer(r'<polyline data-series="([^"]+)"[^>]* points="([^"]*)"',
                                                          panel_html)}


def test_dashboard_has_every_panel_and_one_polyline_per_series(tmp_path):
    path = dashboard.write_dashboard(tmp_path / "report.html", _rows(), "smoke: sts", eta_s=754.0)
    assert path == tmp_path / "report.html"
    text = path.read_text()
    assert text.startswith("<!DOCTYPE html>") and "<script" not in text and "http://" not in text.replace(
        'xmlns="http://www.w3.org/2000/svg"', "")  # self-contained: nothing to fetch
    panels = _panels(text)
    assert set(TITLES) <= set(panels), sorted(set(TITLES) - set(panels))
    expected = {  # finite values per series; KL is on a log axis, so its 0.0 is not drawn
        "Episode return": {"episode_return": 4},
        "Episode length": {"episode_length": 3},
        "Terrain level": {"terrain_level/teacher": 5, "terrain_level/student": 2},
        "Terrain level per type": {"terrain_level/flat": 5},
        "Velocity tracking": {"reward/tracking_lin_vel": 5, "probe/tracking_lin_vel": 5},
        "Action std": {"action_std": 5},
        "Learning rate": {"learning_rate": 5},
        "KL": {"kl": 4},
        "Student share": {"student_ratio": 5},
        "Env steps/s": {"env_steps_per_s": 2},
    }
    for title, series in expected.items():
        assert _polyline_points(panels[title]) == series, title
        assert "no data yet" not in panels[title] or title == "Terrain level per type", title
    assert "gaps: no data yet" in panels["Terrain level per type"]  # an empty series inside a drawn panel
    assert "0.5 (it 5)" in panels["Velocity tracking"]  # per step 0.01 / 0.02 s = 0.5 per second
    for title in ("Air time", "Episode distance"):  # all None: a note instead of an empty axis
        assert "no data yet" in panels[title] and "<svg" not in panels[title], title
    assert "iteration 5" in text and "env steps 5,000" in text and "ETA 12.6 min" in text


def test_polyline_points_follow_the_values(tmp_path):
    rows = [{"iteration": i, "action_std": v} for i, v in ((1, 1.0), (2, 0.5), (3, 0.0))]
    text = dashboard.write_dashboard(tmp_path / "r.html", rows, "t").read_text()
    m = re.search(r'<polyline data-series="action_std"[^>]* points="([^"]*)"', text)
    pts = [tuple(map(float, p.split(","))) for p in m[1].split()]
    xs, ys = zip(*pts, strict=True)
    assert xs[0] < xs[1] < xs[2] and math.isclose(xs[1] - xs[0], xs[2] - xs[1], abs_tol=0.11)  # evenly spaced
    # SVG y points down
    assert ys[0] < ys[1] < ys[2] and math.isclose(ys[1] - ys[0], ys[2] - ys[1], abs_tol=0.11)


def test_unknown_eta_empty_rows_and_escaping(tmp_path):
    text = dashboard.write_dashboard(tmp_path / "r.html", [], "<b>run & co</b>",
                                     eta_s=float("nan")).read_text()
    assert "ETA -" in text and "iteration -" in text
    assert "&lt;b&gt;run &amp; co&lt;/b&gt;" in text and "<b>run" not in text
    assert text.count("no data yet") >= len(TITLES) and "<polyline" not in text
    assert dashboard.format_eta(None) == "-" and dashboard.format_eta(90.0) == "1.5 min"
    assert dashboard.format_eta(7199.0) == "2 h 00 min"


def test_long_series_are_thinned_and_keep_the_newest(tmp_path):
    rows = [{"iteration": i, "kl": 0.01} for i in range(1, 5001)]
    assert len(dashboard.series_points(rows, dashboard.Series("kl", "kl"), max_points=100)) == 100
    assert dashboard.series_points(rows, dashboard.Series("kl", "kl"), max_points=100)[-1] == (5000.0, 0.01)
    text = dashboard.write_dashboard(tmp_path / "r.html", rows, "t", max_points=50).read_text()
    assert _polyline_points(_panels(text)["KL"]) == {"kl": 50}


def test_write_replaces_atomically_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "curves" / "sts" / "report.html"
    dashboard.write_dashboard(path, _rows()[:2], "a")
    first = path.read_text()
    dashboard.write_dashboard(path, _rows(), "a")
    assert path.read_text() != first and "iteration 5" in path.read_text()
    assert sorted(p.name for p in path.parent.iterdir()) == ["report.html"]


def test_rewrite_replaces_the_file_whole_in_a_new_folder_with_no_temp_left(tmp_path):
    path = tmp_path / "run_info" / "sts" / "report.html"  # the folders do not exist yet
    dashboard.write_dashboard(path, [], "first")
    dashboard.write_dashboard(path, [{"iteration": 1, "env_steps": 16}], "second")
    text = path.read_text()
    assert "<title>second</title>" in text and "first" not in text and "iteration 1" in text
    assert [p.name for p in path.parent.iterdir()] == ["report.html"]  # the temp file was renamed over it
    assert path.stat().st_mode & 0o777 == 0o644  # readable by others (mkstemp alone makes 0o600)
