"""Stage 03 run by run (gaphl.perception.unet_runs, issue #32): the stopping rule, the saved training state,
and a run stopped mid-training and between runs that, resumed, gives exactly the uninterrupted result."""

import json

import jax
import numpy as np
import pytest

from gaphl.core import stage_io as sio
from gaphl.perception import unet, unet_camera_terms, unet_runs, unet_training
from gaphl.perception.camera import DepthNoiseConfig, HeightmapAugmentConfig
from gaphl.perception.unet_report import breakdown_context, code_commit


def test_plateau_rule_compares_the_last_window_with_the_best_before():
    rule = unet_training.plateaued
    steps = [100, 200, 300, 400]
    assert not rule(steps[:1], [5.0], 100, 0.01)  # nothing before the window: never
    # at 400 the window is (300, 400]: 3.97 is not 1 % below the best before (4.0)
    assert rule(steps, [5.0, 4.0, 4.0, 3.97], 100, 0.01)
    assert not rule(steps, [5.0, 4.0, 4.0, 3.95], 100, 0.01)  # 1.25 % better: go on
    assert not rule(steps, [5.0, 4.0, 4.0, 4.5], 100, 0.0)  # rule off
    # a fixed window of 300 steps: at 800 it is (500, 800], the best before is 5 (step 500), 3.99 is better
    maes = [9, 8, 7, 6, 5, 4, 4.1, 3.99]
    assert not rule([100 * i for i in range(1, 9)], maes, 300, 0.01)
    assert rule([100 * i for i in range(1, 9)], maes, 200, 0.01)  # (600, 800]: 3.99 vs 4.0


def test_progress_round_trip_and_a_state_of_another_network_is_refused(tmp_path):
    state = {"w": jax.numpy.arange(6.0).reshape(2, 3), "n": (jax.numpy.int32(3), jax.random.PRNGKey(1))}
    unet_training.save_progress(tmp_path / "p.npz", state, {"done": 7})
    back, meta = unet_training.load_progress(tmp_path / "p.npz", state)
    assert meta == {"done": 7}
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(state), strict=True):
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype
    with pytest.raises(ValueError, match="does not fit"):
        unet_training.load_progress(tmp_path / "p.npz", {"w": jax.numpy.zeros((3, 3)), "n": state["n"]})
    assert [p.name for p in tmp_path.iterdir()] == ["p.npz"]  # no temp file left


@pytest.fixture(scope="module")
def tiny():
    splits, _ = unet_training.synthetic_splits(60)
    for d in splits.values():
        d["edge_target"] = unet.edge_targets(d["gt_height"])
    config = unet.UNetConfig(features=(8, 16), variant="ours")
    ctx = breakdown_context(splits["test"], 1, float(np.mean(splits["train"]["gt_height"])))
    return splits, {"ours": config}, ctx


def _train_runs(tiny, root, over_budget, run_info, resume=True):
    splits, configs, ctx = tiny
    store = unet_runs.RunStore(root, {"num_steps": 4}, resume=resume)
    kwargs = {"num_steps": 4, "batch_size": 8, "learning_rate": 2e-3, "weight_decay": 1e-4,
              "flip_augment": True, "eval_every": 2, "eval_batch_size": 8, "run_info_dir": run_info}
    return unet_runs.train_runs(store, ["ours"], [0, 1], configs, splits, ctx, kwargs, 8, {}, over_budget)


def test_a_stopped_run_resumes_to_the_uninterrupted_result(tmp_path, tiny):
    full, missing = _train_runs(tiny, tmp_path / "full", lambda: False, tmp_path / "ri")
    assert not missing and [r.seed for r in full] == [0, 1]
    assert not list((tmp_path / "full" / "progress").iterdir())

    root = tmp_path / "stopped"
    done, missing = _train_runs(tiny, root, lambda: True, tmp_path / "ri")  # stops at seed 0's step 2
    assert not done and missing == [("ours", 0), ("ours", 1)]
    assert (root / "progress" / "ours_seed0.npz").is_file()
    done, missing = _train_runs(tiny, root, lambda: True, tmp_path / "ri")  # finishes seed 0, stops before 1
    assert [r.seed for r in done] == [0] and missing == [("ours", 1)]
    summary = (root / "runs" / "ours_seed0" / "summary.json").stat().st_mtime_ns
    done, missing = _train_runs(tiny, root, lambda: False, tmp_path / "ri")
    assert not missing and (root / "runs" / "ours_seed0" / "summary.json").stat().st_mtime_ns == summary
    for a, b in zip(full, done, strict=True):
        assert a.curve_text() == b.curve_text()
        np.testing.assert_array_equal(a.frames()["mae_cm"], b.frames()["mae_cm"])
        assert (a.unet_dir / unet.PARAMS_FILE).read_bytes() == (b.unet_dir / unet.PARAMS_FILE).read_bytes()
    seed1 = json.loads((root / "runs" / "ours_seed1" / "summary.json").read_text())
    assert seed1["steps"] == 4 and seed1["commit"] == code_commit()  # its code ("" without git)
    assert [(r.variant, r.seed) for r in unet_runs.list_finished(root)] == [("ours", 0), ("ours", 1)]

    # the camera-terms evaluation of finished runs (issue #32, item 3) agrees with the stored test metrics
    test = tiny[0]["test"]
    res = unet_camera_terms.evaluate_runs(full, {"a": test, "b": test}, batch_size=8)
    assert res["runs"]["ours_seed0"]["b"]["mae_cm"] == pytest.approx(float(full[0].frames()["mae_cm"].mean()),
                                                                     rel=1e-5)
    page = unet_camera_terms.render(res, {"a": "full", "b": "paper"}, {"a": 4.0, "b": 2.0}, ["# t"])
    assert "| Ours | 0, 1 |" in page and "| nearest-valid fill of the raw map | - |" in page

    # a run finished before the pit / support groups existed gets them scored from its weights, the rest kept
    npz = root / "runs" / "ours_seed1" / "test_frames.npz"
    with np.load(npz) as z:
        before = {k: z[k] for k in z.files}
    np.savez(npz, **{k: v for k, v in before.items() if not k.startswith(("cells/pit", "cells/support"))})
    assert done[1].missing_groups() == ["pit", "support"]
    again, _ = _train_runs(tiny, root, lambda: False, tmp_path / "ri")
    assert again[1].missing_groups() == []
    with np.load(npz) as z:
        for k, v in before.items():
            np.testing.assert_allclose(z[k], v, rtol=1e-6, err_msg=k)

    with pytest.raises(sio.ExpectedError, match="num_steps"):  # other settings: not continued
        unet_runs.RunStore(root, {"num_steps": 8}, resume=True)
    unet_runs.RunStore(root, {"num_steps": 8}, resume=False)  # without --resume: starts over
    assert not list((root / "runs").iterdir())


def test_every_camera_noise_term_is_classified_and_the_paper_terms_set_turns_off_only_ours():
    fields = {f"noise.{k}" for k in DepthNoiseConfig.__dataclass_fields__}
    fields |= {f"augment.{k}" for k in HeightmapAugmentConfig.__dataclass_fields__}
    fields.remove("noise.edge_threshold_m")  # what counts as an edge pixel: a setting of the edge dropout
    assert set(unet_camera_terms.NOISE_TERMS) == fields  # a new term must say whose it is
    flags = unet_camera_terms.paper_terms_only_flags()
    assert flags[1::2] == ["0"] * (len(flags) // 2)
    off = set(flags[::2])
    assert "--augment.height-bias-std-m" in off and "--noise.edge-dropout-prob" in off
    assert not off & {"--augment.extrinsic-pos-std-m", "--augment.extrinsic-rot-std-rad",
                      "--augment.cell-dropout-prob"}
    assert unet_camera_terms.term_value("augment.height_bias_std_m") == 0.02
