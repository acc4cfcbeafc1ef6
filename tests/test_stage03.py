"""Stage 03 end to end on a tiny synthetic MCAP dataset written with gaphl.perception.dataset's writer:
outputs, report, publishing, the saved U-Net folders, and a clear error on a corrupted dataset."""

import json
import os
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import stage_cli

from gaphl.core import fileio
from gaphl.core import stage_io as sio
from gaphl.perception import dataset, unet, unet_training

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--features", "8", "16", "--num-steps", "20", "--eval-every", "10", "--batch-size", "16",
        "--eval-batch-size", "32", "--variants", "ours", "no_edge", "--seeds", "0"]


def _write_dataset(folder: Path, num_frames: int = 96, frames_per_episode: int = 8, seed: int = 0,
                   config: dict | None = None) -> None:
    rng = np.random.default_rng(seed)
    d = unet.synthetic_frames(rng, num_frames)
    yaw = d["yaw_rad"]
    folder.mkdir(parents=True)
    episode = np.arange(num_frames) // frames_per_episode
    batch = {
        "depth_m": np.full((num_frames, 4, 8), 0.9, np.float32),
        "height_raw": np.nan_to_num(d["raw_height"], nan=0.0),  # the dataset's convention: 0 in holes
        "height_mask": d["mask"] > 0,
        "height_gt": d["gt_height"],
        "base_pos_m": np.zeros((num_frames, 3), np.float32) + [0, 0, 0.9],
        "base_quat_wxyz": np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)],
                                   axis=1).astype(np.float32),
        "command": np.zeros((num_frames, 3), np.float32),
        "episode_id": episode,
        "env_id": episode % 2,
        "terrain_type": d["terrain_type"].astype(np.int64),
        "terrain_level": np.zeros(num_frames, np.int64),
        "sim_time_ns": np.arange(num_frames, dtype=np.int64) * 100_000_000,
    }
    with dataset.DepthDatasetWriter(str(folder / dataset.DATASET_FILE), depth_shape=(4, 8), config=config,
                                    terrain_type_names=unet.SYNTHETIC_TERRAIN_TYPES) as w:
        w.write_batch(batch)
    splits = dataset.split_episodes(episode, (0.7, 0.15, 0.15), seed=0)
    fileio.write_json_atomic(folder / dataset.SPLITS_FILE, {"episodes": splits})
    dataset.write_checksums(str(folder))


SCRIPT = ROOT / "stages" / "03_train_unet.py"


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *argv],
                          capture_output=True, text=True, timeout=900, cwd=ROOT)


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("s02") / "dataset"
    _write_dataset(folder)
    return folder


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, dataset_dir) -> Path:
    root = tmp_path_factory.mktemp("s03")
    r = _run("--out-dir", str(root / "out"), "--dataset-dir", str(dataset_dir), "--publish-dir",
             str(root / "results" / "smoke"), *TINY)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return root


@pytest.mark.slow
def test_stage03_end_to_end_on_a_tiny_mcap(uninterrupted, dataset_dir):
    out, pub = uninterrupted / "out", uninterrupted / "results" / "smoke"
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["variants"]) == {"ours", "no_edge"}
    n_test = metrics["num_frames"]["test"]
    assert n_test > 0 and sum(metrics["num_frames"].values()) == 96
    for variant, row in metrics["variants"].items():
        assert row["num_frames"] == n_test
        assert all(np.isfinite(row[k][0]) and row[k][1] >= 0 for k in ("mae_cm", "bce", "dice")), variant
        assert sum(t["num_frames"] for t in metrics["per_terrain"][variant].values()) == n_test
        assert set(metrics["per_terrain"][variant]) <= set(unet.SYNTHETIC_TERRAIN_TYPES)
    report = (out / "report" / "reconstruction.md").read_text()
    assert "| Ours |" in report and "| w/o edge branch |" in report and "2.64 ± 0.12" in report
    assert (out / "report" / "reconstruction.png").stat().st_size > 10_000
    published = (pub / "reconstruction.md").read_text()
    assert published.startswith(report) and "## This run" in published and "Commit:" in published
    assert "trained at: Ours seed 0 " in published and "commit" not in json.dumps(metrics["runs"])
    assert "2 of 2 (variant, seed) runs finished" in report and (pub / "reconstruction_curves.png").is_file()
    assert not (out / "checkpoints").exists()  # the default checkpoint folder goes once complete
    assert (pub / "reconstruction.png").is_file() and (pub / "error_map.png").is_file()
    assert "onnxruntime" in (pub / "reconstruction_latency.md").read_text()
    assert "## Where the error is" in report and "nearest-valid fill" in report
    rows = [json.loads(x) for x in (out / "report" / "curves" / "ours_seed0.jsonl").read_text().splitlines()]
    assert [row["step"] for row in rows] == [10, 20]
    config = json.loads((out / "config.json").read_text())
    assert config["num_steps"] == 20 and config["variants"] == ["ours", "no_edge"]
    apply_fn, params, cfg = unet.load_unet(out / "unet" / "ours")
    assert cfg.variant == "ours" and cfg.features == (8, 16) and cfg.edge_head
    assert not unet.load_unet(out / "unet" / "no_edge")[2].edge_head
    frames, _, splits = dataset.load_dataset_dir(str(dataset_dir))
    idx = dataset.split_frame_indices(frames["episode_id"], splits, "test")
    height, _ = apply_fn(params, frames["height_raw"][idx], frames["height_mask"][idx].astype(np.float32))
    mae_cm = 100 * np.abs(np.asarray(height) - frames["height_gt"][idx]).mean()
    assert mae_cm == pytest.approx(metrics["variants"]["ours"]["mae_cm"][0], rel=0.05)  # one test batch


@pytest.mark.slow
def test_stage03_stopped_by_max_minutes_reports_what_is_missing_and_resumes_to_the_same_outputs(
        tmp_path, dataset_dir, uninterrupted):
    """The stage as the runner calls a resumable stage: --checkpoint-dir --resume [--max-minutes]."""
    out, ckpt = tmp_path / "out", tmp_path / "ckpt"
    argv = ["--out-dir", str(out), "--dataset-dir", str(dataset_dir), "--checkpoint-dir", str(ckpt),
            "--resume", *TINY]
    r = _run(*argv, "--max-minutes", "1e-6")  # one evaluation's steps (10 of ours' 20), then exit 75
    assert r.returncode == 75 and "state saved" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
    r = _run(*argv, "--max-minutes", "1e-6")  # finishes ours, stops before no_edge: a report of one run
    assert r.returncode == 75, r.stdout[-3000:] + r.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert not metrics["complete"] and metrics["runs"]["missing"] == ["no_edge_seed0"]
    assert "**Missing runs (1):** no_edge_seed0" in (out / "report" / "reconstruction.md").read_text()
    r = _run(*argv)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    full = uninterrupted / "out"
    assert (out / "report" / "reconstruction.md").read_text() == (full / "report" / "reconstruction.md"
                                                                  ).read_text()
    for rel in ("unet/ours/params.msgpack", "unet/no_edge/params.msgpack", "report/curves/ours_seed0.jsonl"):
        assert (out / rel).read_bytes() == (full / rel).read_bytes(), rel
    assert ckpt.is_dir()  # a checkpoint folder that was passed in is the caller's (the runner removes it)


def test_stage03_corrupted_dataset_fails_with_a_clear_message(tmp_path, dataset_dir):
    broken = tmp_path / "dataset"
    broken.mkdir()
    for name in os.listdir(dataset_dir):
        (broken / name).write_bytes((dataset_dir / name).read_bytes())
    data = bytearray((broken / dataset.DATASET_FILE).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (broken / dataset.DATASET_FILE).write_bytes(bytes(data))
    # in process (tests/stage_cli.py): the command's early errors without a fresh interpreter's imports
    r = stage_cli.run_in_process(SCRIPT, "--out-dir", str(tmp_path / "out"), "--dataset-dir", str(broken),
                                 *TINY)
    assert r.returncode != 0
    assert "depth.mcap" in r.stderr and "02" in r.stderr, r.stderr[-2000:]
    r = stage_cli.run_in_process(SCRIPT, "--out-dir", str(tmp_path / "out2"), "--variants", "dice_only")
    assert r.returncode != 0 and "unknown --variants" in r.stderr


def test_validate_split_maps_heights_into_the_policy_range():
    """Datasets from before the height clip (pits at -2.8 m) are mapped into grid.HEIGHT_RANGE_M at load."""
    gt = np.full((1, 25, 17), -0.84, np.float32)
    gt[0, :5] = -2.84                       # a pit
    raw = gt.copy()
    mask = np.ones_like(gt)
    mask[0, -1] = 0.0                       # a hole
    raw[0, -1] = -7.0                       # whatever a hole holds is zeroed
    out = unet_training.validate_split("train", {"raw_height": raw, "mask": mask, "gt_height": gt}, "test")
    np.testing.assert_allclose(out["gt_height"][0, :5], -1.5)
    np.testing.assert_allclose(out["gt_height"][0, 5:], -0.84, rtol=1e-6)
    np.testing.assert_allclose(out["raw_height"][0, :5], -1.5)
    np.testing.assert_array_equal(out["raw_height"][0, -1], 0.0)
    np.testing.assert_allclose(out["raw_height"][0, 5:-1], -0.84, rtol=1e-6)


def test_extra_training_datasets_join_the_training_split_only(tmp_path, dataset_dir):
    """--extra-train-dataset-dirs: every frame of another dataset joins train; val and test stay the main
    dataset's; the data's name carries both checksums; a dataset of another camera is refused."""
    base, _, base_source, _ = unet_training.load_splits(dataset_dir, 0, 0.04)
    extra = tmp_path / "extra" / "dataset"
    _write_dataset(extra, num_frames=40, frames_per_episode=4, seed=1)
    both, names, source, _ = unet_training.load_splits(dataset_dir, 0, 0.04, (extra,))
    assert len(both["train"]["gt_height"]) == len(base["train"]["gt_height"]) + 40
    for split in ("val", "test"):
        np.testing.assert_array_equal(both[split]["gt_height"], base[split]["gt_height"])
    n = len(base["train"]["gt_height"])
    alone, _, _, _ = unet_training.load_splits(extra, 0, 0.04)
    every = np.concatenate([alone[s]["gt_height"] for s in ("train", "val", "test")])
    np.testing.assert_array_equal(both["train"]["gt_height"][n:], every)
    assert both["train"]["edge_target"].shape == both["train"]["gt_height"].shape
    sha = json.loads((extra / dataset.CHECKSUMS_FILE).read_text())[dataset.DATASET_FILE][:12]
    assert source == f"{base_source} + {sha} (train)" and names == tuple(unet.SYNTHETIC_TERRAIN_TYPES)
    other = tmp_path / "other" / "dataset"
    _write_dataset(other, num_frames=16, seed=2, config={"camera": {"footprint_x_m": 1.0}})
    with pytest.raises(sio.ExpectedError, match="its camera differs"):
        unet_training.load_splits(dataset_dir, 0, 0.04, (other,))


def test_fit_gap_script_scores_every_split_with_the_saved_unet(tmp_path, dataset_dir):
    """scripts/unet_fit_gap.py: per split the MAE of the saved U-Net, the pit / support split of it."""
    import importlib.util

    import jax

    spec = importlib.util.spec_from_file_location("unet_fit_gap", ROOT / "scripts" / "unet_fit_gap.py")
    fit_gap = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fit_gap)
    config = unet.UNetConfig(features=(8, 16), variant="ours", default_centre_m=-0.8)
    unet.save_unet(tmp_path / "unet", unet.init_params(config, jax.random.PRNGKey(0)), config)
    rows = fit_gap.fit_table(tmp_path / "unet", dataset_dir, max_frames=1000, batch_size=16)
    splits, _, _, _ = unet_training.load_splits(dataset_dir, 0, 0.04)
    assert [r["split"] for r in rows] == ["train", "val", "test"]
    apply_fn, params, _ = unet.load_unet(tmp_path / "unet")
    for r in rows:
        d = splits[r["split"]]
        assert r["frames"] == len(d["gt_height"]) and sum(r["types"].values()) == r["frames"]
        pred, _ = apply_fn(params, d["raw_height"], d["mask"])
        err = 100 * np.abs(np.asarray(pred) - d["gt_height"])
        pit = d["gt_height"] <= -1.499
        assert r["mae_cm"] == pytest.approx(float(err.mean()), rel=1e-4)
        assert r["support_mae_cm"] == pytest.approx(float(err[~pit].mean()), rel=1e-4)
        assert r["pit_cells"] == pytest.approx(float(pit.mean()))


def test_a_setting_added_later_keeps_older_checkpoint_folders_at_its_default(tmp_path):
    """``level_channel`` joined the Args after checkpoint folders were written: off, it is not in the identity
    (those folders continue); on, it is (a folder trained without it refuses to continue)."""
    ns = runpy.run_path(str(Path(__file__).resolve().parents[1] / "stages" / "03_train_unet.py"))
    off = ns["run_identity"](ns["Args"](out_dir=tmp_path))
    on = ns["run_identity"](ns["Args"](out_dir=tmp_path, level_channel=True))
    assert "level_channel" not in off and on["level_channel"] is True
    assert {k: v for k, v in on.items() if k != "level_channel"} == off
