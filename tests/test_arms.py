"""gaphl.rl.arms: recipe arms side by side (the fake env on the CPU), scores, keep-best, report and pack."""

import io
import json
import os
import tarfile

import pytest

from gaphl.rl import arms

ROOT = arms.ROOT
TINY = ["--env-factory", "fake_env:make_env", "--ppo.num-envs", "4", "--ppo.unroll-length", "4",
        "--ppo.num-epochs",
        "1", "--ppo.num-minibatches", "2", "--log-every", "1", "--num-iterations", "3", "--checkpoint-every",
        "1",
        "--network.pri-encoder-hidden", "8", "--network.pro-encoder-hidden", "8",
        "--network.per-encoder-hidden", "8",
        "--network.head-hidden", "8", "--network.critic-hidden", "8", "--network.pri-latent-dim", "4",
        "--network.per-latent-dim", "4"]


def test_arm_parsing_memory_share_and_argv(tmp_path):
    assert arms.Arm.parse("walk_flat_v2") == arms.Arm("walk_flat_v2", "walk_flat_v2")
    assert arms.Arm.parse("b=walk_flat") == arms.Arm("b", "walk_flat")
    with pytest.raises(ValueError, match="NAME=RECIPE"):
        arms.Arm.parse("=walk_flat")
    assert arms.memory_fraction(3) == "0.300" and arms.memory_fraction(1) == "0.900"
    assert arms.memory_fraction(2, gpu_share=0.6) == "0.300"  # room left for stages 02-03 on the same GPU
    with pytest.raises(ValueError, match="gpu_share"):
        arms.memory_fraction(1, gpu_share=1.5)
    argv = arms.stage01_argv(tmp_path, arms.Arm("b", "walk_flat"), 6.0, 7, ["--ppo.num-envs", "4096"])
    assert argv[argv.index("--recipe") + 1] == "walk_flat" and argv[argv.index("--seed") + 1] == "7"
    assert argv[argv.index("--checkpoint-dir") + 1] == str(tmp_path / "b" / "ckpt") and "--resume" in argv
    assert argv[-2:] == ["--ppo.num-envs", "4096"] and argv[argv.index("--max-minutes") + 1] == "6.0"


def _write_rows(work, name, tracking):
    path = work / name / "ckpt" / "sts" / "metrics.jsonl"
    path.parent.mkdir(parents=True)
    path.write_text("".join(json.dumps({"iteration": i + 1, "env_steps": 96 * (i + 1),
                                        "probe/tracking_lin_vel": t})
                            + "\n" for i, t in enumerate(tracking)))


def test_score_is_the_mean_of_the_last_five_and_keep_best_ranks(tmp_path, capsys):
    _write_rows(tmp_path, "a", [0.9, 0.9, 0.4, 0.4, 0.4, 0.4, 0.4])  # last five: 0.4
    _write_rows(tmp_path, "b", [0.1, 0.5, 0.6, 0.7])  # fewer than five: (0.1 + 0.5 + 0.6 + 0.7) / 4 = 0.475
    a, b, c = arms.Arm("a", "walk_flat"), arms.Arm("b", "walk_flat_v2"), arms.Arm("c", "paper")
    assert arms.score(arms.read_rows(tmp_path, a)) == pytest.approx(0.4)
    assert arms.score(arms.read_rows(tmp_path, b)) == pytest.approx(0.475)
    assert arms.score(arms.read_rows(tmp_path, c)) == float("-inf")  # never ran
    assert arms.keep_best(tmp_path, [a, b, c], 1) == [b]
    assert arms.keep_best(tmp_path, [a, b, c], 2) == [b, a]
    assert arms.keep_best(tmp_path, [a, b, c], 0) == [a, b, c]
    (tmp_path / "arms.json").write_text(json.dumps({"arms": [{"name": "a", "recipe": "walk_flat"},
                                                             {"name": "b", "recipe": "walk_flat_v2"}],
                                                    "calls": []}))
    assert arms.main(["best", "--work", str(tmp_path)]) == 0
    assert capsys.readouterr().out.split() == ["b", str(tmp_path / "b" / "01" / "policies")]


def test_the_report_shows_each_arms_terrain_levels(tmp_path):
    rows = [{"iteration": i, "env_steps": 96 * i, "terrain_level/all": lv,
             "terrain_level/pyramid_stairs_up": 2 * lv}
            for i, lv in enumerate([9.0, 1.0, 2.0, 3.0, 4.0, 5.0], 1)]
    rows.insert(3, {"iteration": 99, "env_steps": 1})  # a row without levels is skipped, not counted as 0
    assert arms.last_mean(rows, "terrain_level/all") == "3.00"  # (1 + 2 + 3 + 4 + 5) / 5
    assert arms.last_mean(rows, "terrain_level/all", n=2) == "4.50"
    assert arms.last_mean(rows, "terrain_level/pyramid_stairs_up") == "6.00"
    assert arms.last_mean(rows, "terrain_level/gaps") == "-"
    path = tmp_path / "a" / "ckpt" / "sts" / "metrics.jsonl"
    path.parent.mkdir(parents=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / "arms.json").write_text(json.dumps({"arms": [{"name": "a", "recipe": "walk_flat"}],
                                                    "calls": []}))
    line = next(x for x in arms.report(tmp_path).splitlines() if x.startswith("| a |"))
    assert "| 3.00 | 6.00 |" in line
    arms.plot(tmp_path, tmp_path / "r.png")
    assert (tmp_path / "r.png").stat().st_size > 0


@pytest.mark.slow
def test_two_arms_side_by_side_then_the_best_continues(tmp_path, monkeypatch):
    """Two recipe arms of the fake env in one call (own processes, own state), a report with both at equal env
    steps, then --keep-best 1 resumes only the leader, and pack returns its transfer checkpoint."""
    monkeypatch.setenv("PYTHONPATH", str(ROOT / "tests") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    work = tmp_path / "ab"
    rc = arms.main(["run", "--work", str(work), "--arms", "a=paper", "b=walk_flat", "--minutes", "0.0001",
                    "--git-sha", "abc123", "--", *TINY])
    assert rc == 0
    state = json.loads((work / "arms.json").read_text())
    assert [x["name"] for x in state["arms"]] == ["a", "b"] and state["calls"][0]["git_sha"] == "abc123"
    assert set(state["calls"][0]["exit"].values()) <= {0, 75}
    for name in ("a", "b"):
        assert (work / name / "01" / "policies" / "sts" / "policy.json").is_file()
        assert "--max-minutes 0.0001 reached" in (work / name / "train.log").read_text()
    text = arms.report(work)
    assert "| a | paper |" in text and "| b | walk_flat |" in text and "abc123" in text
    first = json.loads(json.dumps(state["calls"][0]["env_steps"]))
    rc = arms.main(["run", "--work", str(work), "--keep-best", "1", "--minutes", "10", "--", *TINY])
    assert rc == 0
    state = json.loads((work / "arms.json").read_text())
    leader = state["calls"][1]["arms"]
    assert len(leader) == 1 and state["calls"][1]["env_steps"][leader[0]] > first[leader[0]]
    files = arms.pack(work, tmp_path / "out")
    names = sorted(f.name for f in files)
    assert names[:3] == ["arms.tgz.part00", "arms_report.md", "arms_report.png"] and "best_arm.txt" in names
    assert len(files) <= 8 and all(f.stat().st_size <= 16 * 2**20 for f in files)
    with tarfile.open(fileobj=io.BytesIO(arms.join_parts(tmp_path / "out", "arms.tgz"))) as tar:
        assert "arms.json" in tar.getnames()
    parts = sorted((tmp_path / "out").glob("best_ckpt.tgz.part*"))
    blob = tmp_path / "best.tgz"
    blob.write_bytes(b"".join(p.read_bytes() for p in parts))
    with tarfile.open(blob) as tar:
        assert any("/ckpt/sts/transfer/iter_" in n for n in tar.getnames())
    back = tmp_path / "back"
    arms.main(["unpack", "--files", str(tmp_path / "out"), "--work", str(back)])
    assert json.loads((back / "arms.json").read_text()) == state
    assert list((back / leader[0] / "ckpt" / "sts" / "transfer").glob("iter_*"))
    assert arms.report(back) == arms.report(work)  # the commands keep the paths they ran with
    run_dir = tmp_path / "checkpoints" / "run"
    saved = arms.save(work, leader[0], run_dir)
    assert saved.name.startswith("ckpt_transfer_iter") and (
        run_dir / "policies" / "sts" / "policy.json").is_file()
    again = tmp_path / "again"
    arms.restore(run_dir, again, arms.Arm(leader[0], "walk_flat"))
    assert arms.read_rows(again,
                          arms.Arm(leader[0], "walk_flat")) == arms.read_rows(work, arms.Arm(leader[0], "x"))
    assert list((again / leader[0] / "ckpt" / "sts" / "transfer").glob("iter_*"))
    # a checkpoint-only folder restores (the policy comes with the next call); a policy-only one has no .tgz
    slim = tmp_path / "checkpoints" / "slim"
    arms.save(work, leader[0], slim, policy=False)
    assert not (slim / "policies").exists() and list(slim.glob("ckpt_transfer_iter*.tgz"))
    arms.restore(slim, tmp_path / "again_slim", arms.Arm(leader[0], "walk_flat"))
    assert list((tmp_path / "again_slim" / leader[0] / "ckpt" / "sts" / "transfer").glob("iter_*"))
    assert arms.save(work, leader[0], slim, checkpoint_tgz=False) == slim / "policies"
    assert not list(slim.glob("ckpt_transfer_iter*.tgz")) and (slim / "policies" / "sts").is_dir()
    with pytest.raises(SystemExit, match="no ckpt_transfer"):
        arms.restore(slim, tmp_path / "again_none", arms.Arm(leader[0], "walk_flat"))
    # --every-checkpoint: both arms' transfer checkpoints come back (two arms carried on side by side)
    every = arms.pack(work, tmp_path / "out_all", every_checkpoint=True)
    assert len(every) <= 8 and all(f.stat().st_size <= 16 * 2**20 for f in every)
    arms.unpack(tmp_path / "out_all", tmp_path / "all_back")
    for name in ("a", "b"):
        assert list((tmp_path / "all_back" / name / "ckpt" / "sts" / "transfer").glob("iter_*")), name


def test_split_parts_cut_at_15_mib_and_join_back(tmp_path, monkeypatch):
    """A 25-byte blob at 10 bytes a part -> parts of 10, 10, 5 bytes; join_parts gives the bytes back, and a
    whole file is read as it is (calls before the split returned arms.tgz whole)."""
    monkeypatch.setattr(arms, "PART_BYTES", 10)
    blob = tmp_path / "x.tgz"
    blob.write_bytes(bytes(range(25)))
    parts = arms.split_parts(blob)
    assert [p.name for p in parts] == ["x.tgz.part00", "x.tgz.part01", "x.tgz.part02"]
    assert [p.stat().st_size for p in parts] == [10, 10, 5] and not blob.exists()
    assert arms.join_parts(tmp_path, "x.tgz") == bytes(range(25))
    (tmp_path / "y.tgz").write_bytes(b"whole")
    assert arms.join_parts(tmp_path, "y.tgz") == b"whole" and arms.join_parts(tmp_path, "z.tgz") is None
    with pytest.raises(SystemExit, match="no arms.tgz"):
        arms.unpack(tmp_path / "nothing", tmp_path / "w")


def test_restore_places_a_run_folders_curriculum_where_the_checkpoint_has_none(tmp_path):
    """``_place_curriculum``: the run folder's curriculum.npz goes into a transfer checkpoint without one; one
    that has its own keeps it; a malformed file is an error before anything is copied."""
    import numpy as np

    from gaphl.rl import checkpoint

    run, transfer = tmp_path / "run", tmp_path / "transfer" / "iter_00000005"
    run.mkdir()
    transfer.mkdir(parents=True)
    np.savez(run / "curriculum.npz", terrain_type=np.array([4, 5], np.int32),
             terrain_level=np.array([6, 7], np.int32))
    arms._place_curriculum(run, transfer)
    np.testing.assert_array_equal(checkpoint.transfer_curriculum(transfer)["terrain_level"], [6, 7])
    np.savez(run / "curriculum.npz", terrain_type=np.array([1], np.int32),
             terrain_level=np.array([2], np.int32))
    arms._place_curriculum(run, transfer)  # the checkpoint's own file wins
    np.testing.assert_array_equal(checkpoint.transfer_curriculum(transfer)["terrain_level"], [6, 7])
    arms._place_curriculum(run, None)  # nothing restored: nothing to do
    other = tmp_path / "other" / "iter_00000005"
    other.mkdir(parents=True)
    np.savez(run / "curriculum.npz", terrain_type=np.array([1], np.int32))
    with pytest.raises(ValueError, match="expected terrain_type and terrain_level"):
        arms._place_curriculum(run, other)
    assert not (other / "curriculum.npz").exists()
