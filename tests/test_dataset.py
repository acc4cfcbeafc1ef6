"""MCAP depth dataset: exact round trip, clear errors on damaged files, checksums, episode splits."""

import json
import os

import numpy as np
import pytest

from gaphl import dataset, grid

DEPTH_SHAPE = (4, 6)


def _frames(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    f32 = lambda *s: rng.normal(size=s).astype(np.float32)
    return {
        "depth_m": np.abs(f32(n, *DEPTH_SHAPE)) * np.float32(1 / 3),  # values with long float32 mantissas
        "height_raw": f32(n, *grid.HEIGHTMAP_SHAPE),
        "height_mask": rng.uniform(size=(n, *grid.HEIGHTMAP_SHAPE)) < 0.7,
        "height_gt": f32(n, *grid.HEIGHTMAP_SHAPE),
        "base_pos_m": f32(n, 3),
        "base_quat_wxyz": f32(n, 4),
        "command": f32(n, 3),
        "episode_id": np.arange(n, dtype=np.int64) // 3,
        "env_id": np.arange(n, dtype=np.int64) % 2,
        "terrain_type": np.arange(n, dtype=np.int64) % 6,
        "terrain_level": np.arange(n, dtype=np.int64) % 10,
        "sim_time_ns": np.arange(n, dtype=np.int64) * 100_000_000 + 1_234_567_891,
    }


@pytest.fixture()
def written(tmp_path):
    path = str(tmp_path / dataset.DATASET_FILE)
    frames = _frames(7)
    cfg = {"camera": {"width_px": 6, "height_px": 4}}
    with dataset.DepthDatasetWriter(path, DEPTH_SHAPE, config=cfg, terrain_type_names=["a"] * 6,
                                    chunk_size_bytes=4096) as w:
        w.write_batch(frames)
    return path, frames, cfg


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_round_trip_is_bit_exact(tmp_path, compression):
    path = str(tmp_path / "d.mcap")
    frames = _frames(5, seed=1)
    with dataset.DepthDatasetWriter(path, DEPTH_SHAPE, config={"k": 1}, compression=compression) as w:
        w.write_batch(frames)
    back, meta = dataset.read_dataset(path)
    assert meta["num_frames"] == 5 and meta["depth_shape"] == DEPTH_SHAPE and meta["config"] == {"k": 1}
    assert set(back) == set(dataset.FRAME_FIELDS)
    for k, v in frames.items():
        assert back[k].dtype == dataset.FRAME_FIELDS[k][0], k
        np.testing.assert_array_equal(back[k], v, err_msg=k)
    assert not os.path.exists(path + ".tmp")


def test_abort_leaves_no_file(tmp_path):
    path = str(tmp_path / "d.mcap")
    with pytest.raises(RuntimeError):
        with dataset.DepthDatasetWriter(path, DEPTH_SHAPE) as w:
            w.write_batch(_frames(2))
            raise RuntimeError("boom")
    assert not os.path.exists(path) and not os.path.exists(path + ".tmp")


def test_writer_rejects_nan_and_wrong_shape(tmp_path):
    w = dataset.DepthDatasetWriter(str(tmp_path / "d.mcap"), DEPTH_SHAPE)
    frame = {k: v[0] for k, v in _frames(1).items()}
    with pytest.raises(ValueError, match="non-finite"):
        w.write_frame(frame | {"height_gt": np.full(grid.HEIGHTMAP_SHAPE, np.nan, np.float32)})
    with pytest.raises(ValueError, match="shape"):
        w.write_frame(frame | {"depth_m": np.zeros((3, 3), np.float32)})
    with pytest.raises(KeyError, match="unknown"):
        w.write_frame(frame | {"typo": 1})
    w.abort()


@pytest.mark.parametrize("keep_fraction", [0.5, 0.97])
def test_truncated_file_gives_clear_error(written, keep_fraction):
    path, _, _ = written
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[: int(len(data) * keep_fraction)])
    with pytest.raises(dataset.DatasetError, match=r"depth\.mcap.*re-run stage 02"):
        dataset.read_dataset(path)


def test_corrupted_byte_gives_clear_error(written):
    path, _, _ = written
    data = bytearray(open(path, "rb").read())
    data[len(data) // 3] ^= 0xFF  # inside a compressed chunk: CRC or decompression fails
    open(path, "wb").write(bytes(data))
    with pytest.raises(dataset.DatasetError, match=r"depth\.mcap"):
        dataset.read_dataset(path)


def test_missing_file_error_names_it(tmp_path):
    with pytest.raises(dataset.DatasetError, match="nope.mcap.*not found"):
        dataset.read_dataset(str(tmp_path / "nope.mcap"))


def test_checksums_reject_modified_file(written):
    path, frames, _ = written
    d = os.path.dirname(path)
    sums = dataset.write_checksums(d)
    assert sums[dataset.DATASET_FILE] == dataset.sha256_file(path)
    dataset.verify_checksums(d)
    with open(path, "ab") as f:
        f.write(b"x")
    with pytest.raises(dataset.DatasetError, match="sha256"):
        dataset.verify_checksums(d)


def test_split_episodes_disjoint_cover_and_deterministic():
    eps = np.repeat(np.arange(20), 4)
    s = dataset.split_episodes(eps, (0.8, 0.1, 0.1), seed=3)
    assert (len(s["train"]), len(s["val"]), len(s["test"])) == (16, 2, 2)
    assert sorted(s["train"] + s["val"] + s["test"]) == list(range(20))
    assert s == dataset.split_episodes(eps, (0.8, 0.1, 0.1), seed=3)
    idx = dataset.split_frame_indices(eps, s, "val")
    assert len(idx) == 8 and set(eps[idx]) == set(s["val"])
    small = dataset.split_episodes(np.arange(3), seed=0)  # tiny smoke runs still get every split
    assert all(len(v) == 1 for v in small.values())


def test_iter_batches_covers_indices_once():
    frames = _frames(7)
    seen = np.concatenate([b["sim_time_ns"] for b in dataset.iter_batches(frames, np.arange(7), 3, seed=0)])
    assert sorted(seen.tolist()) == frames["sim_time_ns"].tolist()
    assert [len(b["episode_id"]) for b in dataset.iter_batches(frames, np.arange(7), 3, drop_last=True)] == [3, 3]


def test_load_dataset_dir(written):
    path, frames, _ = written
    d = os.path.dirname(path)
    splits = dataset.split_episodes(frames["episode_id"], seed=0)
    dataset.write_json_atomic(os.path.join(d, dataset.SPLITS_FILE), {"episodes": splits})
    dataset.write_checksums(d)
    back, meta, s = dataset.load_dataset_dir(d)
    assert s == splits and meta["terrain_type_names"] == ["a"] * 6
    np.testing.assert_array_equal(back["depth_m"], frames["depth_m"])


def test_generic_mcap_reader_sees_typed_json_channels(written):
    """Standard tools (here: the plain mcap reader) see one JSON-schema channel per stream."""
    from mcap.reader import make_reader

    path, frames, _ = written
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert topics == {"/depth": "foxglove.RawImage", "/height_raw": "foxglove.RawImage",
                          "/height_mask": "foxglove.RawImage", "/height_gt": "foxglove.RawImage",
                          "/base_pose": "foxglove.PoseInFrame", "/frame_info": "gaphl.DepthFrameInfo"}
        assert all(summary.schemas[c.schema_id].encoding == "jsonschema" for c in summary.channels.values())
        infos = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/frame_info"])]
    assert [i["episode_id"] for i in infos] == frames["episode_id"].tolist()
    assert infos[1]["terrain_type_name"] == "a" and infos[1]["command"] == frames["command"][1].tolist()
