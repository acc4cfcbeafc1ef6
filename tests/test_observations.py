"""gaphl.observations: the one layout of observations and actions (sizes by hand from the robot's 31 joints)."""

from gaphl import mirror
from gaphl import observations as O
from gaphl.deploy import bundle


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
    assert bundle.O_PRO_SEGMENTS is O.O_PRO_LAYOUT and bundle.O_PRO_DIM == O.O_PRO_SIZE
    assert [n for n, _ in O.O_PRO_LAYOUT] == ["command", "base_ang_vel", "projected_gravity",
                                              "joint_pos_minus_default", "joint_vel", "previous_action", "gait"]
