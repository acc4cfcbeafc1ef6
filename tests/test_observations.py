"""gaphl.sim.observations: the one layout of observations and actions (sizes by hand from
the robot's 31 joints)."""


from gaphl.deploy import export
from gaphl.sim import mirror
from gaphl.sim import observations as O


def test_sizes_by_hand():
    assert O.O_PRO_SIZE == 3 + 3 + 3 + 31 + 31 + 32 + 3 == 106
    assert O.O_PRI_SIZE == 3 + 31 + 31 + 6 + 2 + 1 == 74
    assert O.ACTION_SIZE == 32 and O.HEIGHT_MAP_SIZE == 25 * 17
    assert O.observation_sizes(10) == {"o_pro": (106,), "o_pro_noisy": (106,), "o_pri": (74,),
                                       "height_gt": (425,), "height_noisy": (425,), "o_his": (1060,)}


def test_slices_tile_the_vectors_in_order():
    assert O.O_PRO_SLICES["joint_pos_minus_default"] == slice(9, 40)
    assert O.O_PRO_SLICES["previous_action"] == slice(71, 103) and O.O_PRO_SLICES["gait"] == slice(103, 106)
    assert O.O_PRI_SLICES["foot_force"] == slice(65, 71) and O.O_PRI_SLICES["base_height"] == slice(73, 74)
    assert O.ACTION_SLICES == {"joint_targets": slice(0, 31), "gait_frequency": slice(31, 32)}


def test_mirror_and_deploy_use_the_same_layout():
    assert mirror.O_PRO_LAYOUT is O.O_PRO_LAYOUT and mirror.O_PRI_LAYOUT is O.O_PRI_LAYOUT
    cfg = export.default_deploy_config(history_length=10, action_scale_rad=0.25)
    assert tuple(zip(cfg.o_pro_segment_names, cfg.o_pro_segment_sizes, strict=True)) == O.O_PRO_LAYOUT
    assert cfg.o_pro_dim == O.O_PRO_SIZE
    assert [n for n, _ in O.O_PRO_LAYOUT] == ["command", "base_ang_vel", "projected_gravity",
                                              "joint_pos_minus_default", "joint_vel", "previous_action",
                                              "gait"]


def _jax_modules_after_importing(modules: str) -> list[str]:
    import os
    import subprocess
    import sys

    code = f"import sys; import {modules}; print(len([m for m in sys.modules if m.split('.')[0] == 'jax']))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    return int(out.stdout.strip())


def test_the_deploy_runtime_imports_without_jax():
    """The robot-side runtime (bundle, runtime, rotations, control) runs on numpy + onnxruntime; so does the
    native-MuJoCo loop around it (native_loop, the fall predicate)."""
    assert _jax_modules_after_importing("gaphl.deploy.runtime, gaphl.core.rotations, gaphl.sim.control, "
                                        "gaphl.deploy.native_loop, gaphl.sim.terminations") == 0


def test_observations_import_without_jax():
    assert _jax_modules_after_importing("gaphl.sim.observations") == 0


def test_string_modes_are_literals_checked_at_runtime():
    """core.modes.check_literals: a Literal-typed mode field refuses a value outside its
    choices, naming them."""
    import dataclasses
    from typing import Literal

    import pytest

    from gaphl.core.modes import check_literals

    @dataclasses.dataclass
    class Cfg:
        mode: Literal["a", "b"] = "a"
        other: str = "anything"

        def __post_init__(self):
            check_literals(self)

    assert Cfg("b").mode == "b" and Cfg(other="zzz").other == "zzz"
    with pytest.raises(ValueError, match=r"Cfg.mode='c'; choose one of \('a', 'b'\)"):
        Cfg("c")
    from gaphl.rl.ppo import PPOConfig
    from gaphl.sim import env as env_lib

    with pytest.raises(ValueError, match="PPOConfig.gate_mode='perf'"):
        PPOConfig(gate_mode="perf")
    with pytest.raises(ValueError, match="EnvConfig.pd_gains='medium'; choose one of \\('stiff', 'soft'\\)"):
        dataclasses.replace(env_lib.default_config(), pd_gains="medium")
