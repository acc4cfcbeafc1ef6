"""scripts/unet_paper_chain.py's kept copy: finished runs outlive the work dir (a fresh clone has no
``artifacts/``), the running run's state travels only when asked (``--keep-progress``); a recollected dataset
unlike the kept one stops the chain."""

import argparse
import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("unet_paper_chain", ROOT / "scripts" / "unet_paper_chain.py")
chain = importlib.util.module_from_spec(spec)
spec.loader.exec_module(chain)


def _run(folder: Path, variant: str, seed: int) -> None:
    (folder / "unet").mkdir(parents=True)
    (folder / "unet" / "params.msgpack").write_bytes(b"w" * 10)
    (folder / "summary.json").write_text(json.dumps({"variant": variant, "seed": seed}))


def test_keep_then_restore_round_trip(tmp_path):
    a = argparse.Namespace(work_dir=tmp_path / "work", keep_dir=str(tmp_path / "kept"))
    ck = a.work_dir / "03_x_checkpoints"
    (ck / "progress").mkdir(parents=True)
    (ck / "identity.json").write_text('{"num_steps": 4000}')
    _run(ck / "runs" / "ours_seed0", "ours", 0)
    (ck / "runs" / ".ours_seed1.tmp").mkdir()  # a run being written: not kept
    (ck / "progress" / "ours_seed1.npz").write_bytes(b"state-1")
    chain.keep_runs(a, "03_x", back=False)
    kept = tmp_path / "kept" / "03_x"
    assert (kept / "runs" / "ours_seed0" / "unet" / "params.msgpack").read_bytes() == b"w" * 10
    assert sorted(p.name for p in (kept / "runs").iterdir()) == ["ours_seed0"]
    assert not (kept / "progress").exists()  # the running run's state does not travel

    # a fresh clone: the work dir is gone; the kept copy comes back
    shutil.rmtree(a.work_dir)
    chain.keep_runs(a, "03_x", back=True)
    assert json.loads((ck / "identity.json").read_text()) == {"num_steps": 4000}
    assert (ck / "runs" / "ours_seed0" / "summary.json").is_file()

    # a finished run the work dir has is not copied over; a new one is kept
    (ck / "runs" / "ours_seed0" / "unet" / "params.msgpack").write_bytes(b"v" * 10)
    chain.keep_runs(a, "03_x", back=True)
    assert (ck / "runs" / "ours_seed0" / "unet" / "params.msgpack").read_bytes() == b"v" * 10
    _run(ck / "runs" / "ours_seed1", "ours", 1)
    chain.keep_runs(a, "03_x", back=False)
    assert (kept / "runs" / "ours_seed1" / "summary.json").is_file()


def test_kept_dataset_checksums(tmp_path):
    a = argparse.Namespace(work_dir=tmp_path / "work", keep_dir=str(tmp_path / "kept"))
    folder = a.work_dir / "02"
    (folder / "dataset").mkdir(parents=True)
    (folder / "dataset" / "checksums.json").write_text('{"frames.mcap": "abc"}')
    assert chain.check_kept_dataset(a, folder) == 0  # first time: kept
    assert (tmp_path / "kept" / "datasets" / "02.checksums.json").read_text() == '{"frames.mcap": "abc"}'
    assert chain.check_kept_dataset(a, folder) == 0  # the same frames again
    (folder / "dataset" / "checksums.json").write_text('{"frames.mcap": "abd"}')
    assert chain.check_kept_dataset(a, folder) == 4  # a collection that did not reproduce them
    a.keep_dir = ""
    assert chain.check_kept_dataset(a, folder) == 0  # nothing kept, nothing checked


def test_step_cap_names():
    assert chain.step_cap("level_more_frames_16000steps") == (False, 16000)
    assert chain.step_cap("table_level_more_frames_8000steps") == (True, 8000)
    assert chain.step_cap("level_more_frames_0steps") is None
    assert chain.step_cap("level_more_frames") is None
    assert chain.step_cap("table_level_channel") is None


def test_level_more_frames_table_continues_the_capped_folder(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(chain, "collect",
                        lambda tree, a, folder, extra: calls.append(("collect", folder.name)) or 0)
    monkeypatch.setattr(chain, "train", lambda tree, a, data, name, publish, flags, after=None:
                        calls.append(("train", name, publish, flags, after is not None)) or 0)
    a = argparse.Namespace(work_dir=tmp_path, next_pit_carve_depth_m=0.3, more_frames=20, more_frames_2=60,
                           level_more_frames_publish_dir="results/experiments/x_level_more_frames",
                           table_level_publish_dir="results/experiments/x_table_level_channel",
                           paper_terms_flags=["--paper-terms"])
    assert chain.level_more_frames(tmp_path, tmp_path, a, [], num_steps=16000) == 0
    ours_run = calls[-1]
    assert ours_run[1:3] == ("03_level_more_frames_16000steps",
                             "results/experiments/x_level_more_frames_16000steps")
    assert ours_run[3]["--variants"] == ["ours"] and ours_run[3]["--num-steps"] == ["16000"]
    calls.clear()
    assert chain.level_more_frames(tmp_path, tmp_path, a, [], num_steps=16000, table=True) == 0
    table_run = calls[-1]
    assert ("collect", "02_pit_carving_paper_terms") in calls
    assert table_run[1:3] == ("03_level_more_frames_16000steps",
                              "results/experiments/2026-12-22_unet_paper_table_level_more_frames_16000steps")
    assert "--variants" not in table_run[3] and "--seeds" not in table_run[3]
    assert table_run[3]["--level-channel"] == [] and len(table_run[3]["--extra-train-dataset-dirs"]) == 2
    assert table_run[4]  # the camera-terms page follows


def test_level_stones_adds_a_stones_only_collection_at_a_pinned_commit(tmp_path, monkeypatch):
    assert chain.stones_step("level_stones60k_16000steps") == (False, 60_000, 16000)
    assert chain.stones_step("table_level_stones60k_32000steps") == (True, 60_000, 32000)
    assert chain.stones_step("level_stones0k_16000steps") is None
    assert chain.stones_step("level_more_frames_16000steps") is None
    calls = []
    monkeypatch.setattr(chain, "collect", lambda tree, a, folder, extra:
                        calls.append(("collect", tree.name, folder.name, extra)) or 0)
    monkeypatch.setattr(chain, "train", lambda tree, a, data, name, publish, flags, after=None:
                        calls.append(("train", name, publish, flags, after is not None)) or 0)
    monkeypatch.setattr(chain, "worktree", lambda commit, root: root / commit[:12])
    a = argparse.Namespace(work_dir=tmp_path / "work", keep_dir=str(tmp_path / "kept"),
                           next_pit_carve_depth_m=0.3, more_frames=20, more_frames_2=60,
                           level_more_frames_publish_dir="results/experiments/x_level_more_frames")
    head = tmp_path / "code" / "head"
    head.mkdir(parents=True)
    sha = chain.subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                               check=True).stdout
    monkeypatch.setattr(chain.subprocess, "run", lambda *args, **kw: argparse.Namespace(stdout=sha))
    assert chain.level_stones(head, tmp_path / "code" / "collect", a, 60_000, 16000, ["0"]) == 0
    stones = [c for c in calls if c[0] == "collect" and c[2] == "02_stones60k_pit_carving"]
    assert len(stones) == 1 and stones[0][1] == "head"           # the chain's commit, not the collect one
    extra = stones[0][3]
    assert extra[extra.index("--terrain-types") + 1] == "stepping_stones"
    assert extra[extra.index("--seed") + 1] == "3" and extra[extra.index("--num-frames") + 1] == "60000"
    record = tmp_path / "kept" / "datasets" / "02_stones60k_pit_carving.commit.txt"
    assert record.read_text() == sha
    run = calls[-1]
    assert run[1:3] == ("03_level_stones60k_16000steps",
                        "results/experiments/2026-12-22_unet_paper_level_stones60k_16000steps")
    assert run[3]["--num-steps"] == ["16000"] and run[3]["--level-channel"] == []
    assert [Path(d).parent.name for d in run[3]["--extra-train-dataset-dirs"]] == [
        "02_more_pit_carving", "02_more2_pit_carving", "02_stones60k_pit_carving"]
    # a fresh clone collects the stones again at the recorded commit
    calls.clear()
    assert chain.level_stones(head, tmp_path / "code" / "collect", a, 60_000, 16000, ["0"]) == 0
    assert [c[1] for c in calls if c[0] == "collect" and c[2] == "02_stones60k_pit_carving"] == [sha[:12]]
    # the table: all four variants in the same folder, the paper-terms test set and its page after it
    calls.clear()
    a.paper_terms_flags = ["--paper-terms"]
    assert chain.level_stones(head, tmp_path / "code" / "collect", a, 60_000, 16000, [], table=True) == 0
    terms = ("collect", "collect", "02_pit_carving_paper_terms", [*chain.carve_flags(a), "--paper-terms"])
    assert terms in calls
    table = calls[-1]
    assert table[1:3] == ("03_level_stones60k_16000steps",
                          "results/experiments/2026-12-22_unet_paper_table_level_stones60k_16000steps")
    assert "--variants" not in table[3] and "--seeds" not in table[3] and table[4]


def _progress(path: Path, done: int) -> None:
    from gaphl.perception import unet_training
    unet_training.save_progress(path, {"w": np.full(3, float(done))}, {"done": done})


def test_running_run_progress_travels_only_when_asked(tmp_path):
    a = argparse.Namespace(work_dir=tmp_path / "work", keep_dir=str(tmp_path / "kept"), keep_progress=False)
    ck, kept = a.work_dir / "03_x_checkpoints", tmp_path / "kept" / "03_x"
    (ck / "progress").mkdir(parents=True)
    (ck / "identity.json").write_text('{"num_steps": 16000}')
    _progress(ck / "progress" / "ours_seed0.npz", 3250)
    chain.keep_runs(a, "03_x", back=False)
    assert not (kept / "progress").exists()                      # the chain's own copies leave it
    a.keep_progress = True                                        # --keep-now --keep-progress
    chain.keep_runs(a, "03_x", back=False)
    assert chain.progress_steps(kept / "progress" / "ours_seed0.npz") == 3250

    # a fresh clone continues from the kept state; a work dir that is farther keeps its own
    shutil.rmtree(a.work_dir)
    a.keep_progress = False
    chain.keep_runs(a, "03_x", back=True)
    assert chain.progress_steps(ck / "progress" / "ours_seed0.npz") == 3250
    _progress(ck / "progress" / "ours_seed0.npz", 4000)
    chain.keep_runs(a, "03_x", back=True)
    assert chain.progress_steps(ck / "progress" / "ours_seed0.npz") == 4000

    # a corrupt kept file is not restored
    (kept / "progress" / "ours_seed1.npz").write_bytes(b"not an npz")
    assert chain.progress_steps(kept / "progress" / "ours_seed1.npz") == -1
    chain.keep_runs(a, "03_x", back=True)
    assert not (ck / "progress" / "ours_seed1.npz").exists()
    (kept / "progress" / "ours_seed1.npz").unlink()

    # the run finishes: the chain's next copy keeps the run and drops the kept progress file
    (ck / "progress" / "ours_seed0.npz").unlink()
    _run(ck / "runs" / "ours_seed0", "ours", 0)
    chain.keep_runs(a, "03_x", back=False)
    assert (kept / "runs" / "ours_seed0" / "summary.json").is_file()
    assert not (kept / "progress").exists()


def test_code_here_runs_this_checkout_without_git(tmp_path, monkeypatch):
    """A device machine's copy has no git history: with --code-here every stage runs from the checkout, the
    records name the given SHA, stage 02 gets --collect-flags, and the stones pages carry their own tag."""
    def no_git(*args, **kw):
        raise AssertionError("git called in --code-here mode")
    monkeypatch.setattr(chain, "worktree", no_git)
    monkeypatch.setattr(chain.subprocess, "run", no_git)
    monkeypatch.setattr(chain, "profile_args", lambda tree, stage, profile: ["--num-frames", "10"])
    argvs = []

    def fake_stage(tree, argv):
        argvs.append((tree, argv))
        out = Path(argv[argv.index("--out-dir") + 1])
        (out / "dataset").mkdir(parents=True)
        (out / "dataset" / "checksums.json").write_text(json.dumps({"depth.mcap": str(len(argvs))}))
        return 0
    monkeypatch.setattr(chain, "call", fake_stage)
    trained = []
    monkeypatch.setattr(chain, "train", lambda tree, a, data, name, publish, flags, after=None:
                        trained.append((tree, name, publish)) or 0)
    sha = "f" * 40
    a = argparse.Namespace(work_dir=tmp_path / "work", keep_dir=str(tmp_path / "kept"), code_here=sha,
                           next_pit_carve_depth_m=0.3, more_frames=20, more_frames_2=60, profile="paper",
                           level_more_frames_publish_dir="results/experiments/x_level_more_frames",
                           stones_publish_tag="2026-12-25_unet_paper_gpu",
                           collect_flags=["--compression", "none"], policies_dir=tmp_path / "policies")
    a.work_dir.mkdir()
    assert chain.code_tree(a, "HEAD") == chain.ROOT
    assert chain.level_stones(chain.ROOT, chain.ROOT, a, 60_000, 16000, ["0"]) == 0
    assert len(argvs) == 4 and all(tree == chain.ROOT for tree, _ in argvs)  # 3 carved + the stones
    assert all(argv[-2:] == ["--compression", "none"] for _, argv in argvs)
    stones = argvs[-1][1]
    assert stones[stones.index("--terrain-types") + 1] == "stepping_stones"
    assert (tmp_path / "kept" / "datasets" / "02_stones60k_pit_carving.commit.txt").read_text() == sha + "\n"
    assert trained == [(chain.ROOT, "03_level_stones60k_16000steps",
                        "results/experiments/2026-12-25_unet_paper_gpu_level_stones60k_16000steps")]
    # the datasets' checksums were kept: the same collection again is checked against them, not redone
    assert chain.level_stones(chain.ROOT, chain.ROOT, a, 60_000, 16000, ["0"]) == 0 and len(argvs) == 4


def test_stones_step_at_another_lambda_edge_trains_in_its_own_folder(tmp_path, monkeypatch):
    assert chain.stones_step("level_stones60k_32000steps_edge2") == (False, 60_000, 32000)
    assert chain.stones_step("table_level_stones60k_32000steps_edge1p5") == (True, 60_000, 32000)
    assert chain.stones_edge("table_level_stones60k_32000steps_edge1p5") == "1p5"
    assert chain.stones_edge("level_stones60k_32000steps") == ""
    assert chain.stones_step("level_stones60k_32000steps_edge") is None
    monkeypatch.setattr(chain, "collect", lambda tree, a, folder, extra: 0)
    trained = []
    monkeypatch.setattr(chain, "train", lambda tree, a, data, name, publish, flags, after=None:
                        trained.append((name, publish, flags)) or 0)
    a = argparse.Namespace(work_dir=tmp_path / "work", keep_dir="", next_pit_carve_depth_m=0.3,
                           more_frames=20, more_frames_2=60,
                           level_more_frames_publish_dir="results/experiments/x")
    assert chain.level_stones(chain.ROOT, chain.ROOT, a, 60_000, 32000, ["0"], edge="1p5") == 0
    name, publish, flags = trained[0]
    assert name == "03_level_stones60k_32000steps_edge1p5"
    assert publish == "results/experiments/2026-12-22_unet_paper_level_stones60k_32000steps_edge1p5"
    assert flags["--lambda-edge"] == ["1.5"] and flags["--variants"] == ["ours"]
    trained.clear()
    assert chain.level_stones(chain.ROOT, chain.ROOT, a, 60_000, 32000, ["0"]) == 0
    assert "--lambda-edge" not in trained[0][2]  # the profile's
