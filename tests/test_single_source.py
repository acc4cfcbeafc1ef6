"""Values that must agree across the library and the stages are defined in one place (issue #16).

Each check greps ``src/``, ``stages/`` and ``pipeline.yaml`` for the literal *definitions* of one value and
fails if any file outside its owner defines it. ``NOT_YET_FIXED`` names the places that still carry a copy:
they belong to files whose owners read the value from the artifact instead (see the issue); the lead removes
each entry together with the copy. An entry whose copy is gone fails too, so the list cannot go stale.
"""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# value -> (owner file, regex of a definition)
DEFINITIONS = {
    "camera width 64 px": ("src/gaphl/perception/camera.py",
                           r"width_px\s*:\s*(int\s*=\s*)?64\b|width_px\s*=\s*64\b"),
    "action scale": ("src/gaphl/sim/env.py",
                     r"action_scale_rad\s*:\s*(float\s*=\s*)?\d|action_scale_rad\s*=\s*\d"),
    "fall height 0.45 m": ("src/gaphl/sim/terminations.py",
                           r"(?i)base_height\w*\s*(:\s*float\s*=|:|=)\s*0\.45\b"),
    "fall tilt 1.0 rad": ("src/gaphl/sim/terminations.py", r"(?i)tilt\w*\s*(:\s*float\s*=|:|=)\s*1\.0\b"),
    "PD law": ("src/gaphl/sim/control.py", r"kp\w*\)?\s*\*\s*\(\s*q_target\w*\s*-\s*q\w*\)\s*-\s*"),
    "sha256_file": ("src/gaphl/core/fileio.py", r"^def sha256_file\("),
    "atomic JSON/text write": ("src/gaphl/core/fileio.py", r"^def (write_json\w*|\w*atomic\w*)\("),
    "quaternion helpers": ("src/gaphl/core/rotations.py",
                           r"^def (quat_\w+|\w*_quat|yaw_rotate\w*|\w*_yaw|projected_gravity)\(|arctan2\(2"),
    "o_pro layout": ("src/gaphl/sim/observations.py",
                     r"\(\s*\"joint_vel\"\s*,\s*(31|rc\.NUM_JOINTS|NJ)\s*\)"),
}

# (value, file): copies in files this change does not own; each line says what replaces it
NOT_YET_FIXED: set[tuple[str, str]] = set()

# a name that matches a pattern but is not a copy of the value
NOT_A_COPY = {
    # write_jsonl: JSON lines through fileio.write_text_atomic
    ("atomic JSON/text write", "src/gaphl/rl/training_run.py"),
    # mirror_quat_wxyz: the left-right mirror map of a quaternion
    ("quaternion helpers", "src/gaphl/sim/mirror.py"),
}


def _files():
    yield ROOT / "pipeline.yaml"
    for top in ("src", "stages"):
        yield from sorted((ROOT / top).rglob("*.py"))


def _definers(pattern: str) -> set[str]:
    rx = re.compile(pattern, re.MULTILINE)
    return {str(f.relative_to(ROOT)) for f in _files() if f.is_file() and rx.search(f.read_text())}


@pytest.mark.parametrize("value", sorted(DEFINITIONS))
def test_value_is_defined_once(value):
    owner, pattern = DEFINITIONS[value]
    found = _definers(pattern)
    assert owner in found, f"{value}: the pattern no longer finds the owner {owner}; fix the pattern"
    allowed = {owner} | {f for v, f in NOT_YET_FIXED | NOT_A_COPY if v == value}
    extra = found - allowed
    assert not extra, f"{value} is defined in {sorted(extra)} as well as in {owner}: import it from {owner}"
    stale = {f for v, f in NOT_YET_FIXED if v == value} - found
    assert not stale, f"{value}: {sorted(stale)} no longer defines it; remove it from NOT_YET_FIXED"


def test_patterns_catch_a_copy(tmp_path):
    """Each pattern matches the form of definition it is meant to catch (so a pass is not vacuous)."""
    samples = {
        "camera width 64 px": "    camera_width_px: int = 64\n",
        "action scale": "    action_scale_rad: float = 0.3\n",
        "fall height 0.45 m": "    min_base_height_m: float = 0.45\n",
        "fall tilt 1.0 rad": "    fall_tilt_rad: float = 1.0\n",
        "PD law": "    tau = kp * (q_target - q) - kd * qd\n",
        "sha256_file": "def sha256_file(path):\n",
        "atomic JSON/text write": "def _atomic_write_text(path, text):\n",
        "quaternion helpers": "def quat_to_euler(q):\n",
        "o_pro layout": '    ("joint_vel", 31),\n',
    }
    assert set(samples) == set(DEFINITIONS)
    for value, text in samples.items():
        assert re.search(DEFINITIONS[value][1], text, re.MULTILINE), value
