"""scripts/torque_excess.py's measure of a torque-limit failure, on a hand-made torque record."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("torque_excess", ROOT / "scripts" / "torque_excess.py")
torque_excess = importlib.util.module_from_spec(spec)
spec.loader.exec_module(torque_excess)


def test_excess_over_the_failing_run():
    limit = np.array([50.0, 60.0])
    tau = np.zeros((40, 2))
    tau[5:9, 0] = 80.0  # a short saturation of joint 0 first: not the failing run
    tau[10:16, 0] = 55.0  # joint 0 within the failing run's first 6 steps: 5 N m over
    tau[10:16, 1] = -70.0  # joint 1 too
    tau[16:40, 1] = -70.0  # then joint 1 alone: 10 N m over, negative demand
    mean, peak, sign, share = torque_excess.failing_run_excess(tau, limit, joint=1, max_run_steps=25)
    assert (mean, peak, sign, share) == pytest.approx((10.0, 10.0, -1.0, 1.0))  # steps 10..35, joint 1 over
    mean0, _, _, share0 = torque_excess.failing_run_excess(tau, limit, joint=0, max_run_steps=25)
    assert mean0 == pytest.approx(5.0 * 6 / 26) and share0 == pytest.approx(6 / 26)
    with pytest.raises(ValueError):
        torque_excess.failing_run_excess(tau[:30], limit, joint=1, max_run_steps=25)
